"""One UDP socket pair shared by a swarm of Tellos, and the routing of what comes back.

Every Tello listens for text commands on its own UDP port 8889 and answers to the address and
port the command came from; it pushes its state string at ~10 Hz to port 8890 of the PC that
sent it ``command``. With several drones on one network, the PC therefore sees all answers
arriving from ``(drone_ip, 8889)`` and all state packets arriving on one local port.
:class:`TelloSwarmSocket` owns one command socket (any local port) and one optional state
socket (default local port 8890) for the whole swarm. A single receiver thread reads both and
routes:

* a command reply by its source ``(ip, port)`` into the queue of the
  :class:`~resform.deployment.tello.TelloLink` registered for that address (falling back to
  the source ip alone when exactly one link has that ip); unknown sources are counted and
  dropped;
* a state packet by its source ip into a "latest state" table.

Why not djitellopy: it binds ``0.0.0.0:8889`` (and 8890) itself, so a fake drone on
``127.0.0.x:8889`` cannot coexist with it on one host, its addresses and ports are not all
configurable, and its reply handling has no protection against late replies. This is a small
own client with every address and port configurable, so tests run on loopback only.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import selectors
import socket
import threading
import time
from typing import TYPE_CHECKING, Any

from resform.deployment.links import LinkError
from resform.deployment.tello_protocol import (
    TELLO_COMMAND_PORT,
    TELLO_STATE_PORT,
    Address,
    StateSample,
    decode_datagram,
    normalise_ip,
    parse_state,
)

if TYPE_CHECKING:
    from resform.deployment.tello import TelloLink

__all__ = ["TelloSwarmSocket"]

logger = logging.getLogger(__name__)


class TelloSwarmSocket:
    """One UDP command socket (+ optional state socket) shared by many Tellos.

    Parameters
    ----------
    local_address:
        Local address to bind both sockets to (``"0.0.0.0"`` on the flight PC, ``"127.0.0.1"``
        in tests).
    command_port:
        Local port of the command socket; 0 picks a free one (the Tellos answer to whatever
        port the command came from).
    state_port:
        Local port the Tellos push state to (8890 on real drones; 0 picks a free one; ``None``
        disables the state socket).
    queue_size:
        Capacity of each drone's reply queue; when full, the oldest reply is dropped.
    """

    def __init__(
        self,
        local_address: str = "0.0.0.0",
        command_port: int = 0,
        state_port: int | None = TELLO_STATE_PORT,
        *,
        queue_size: int = 64,
        recv_size: int = 2048,
    ) -> None:
        self._recv_size = recv_size
        self._queue_size = queue_size
        self._lock = threading.Lock()
        self._routes: dict[Address, queue.Queue[tuple[float, bytes]]] = {}
        self._states: dict[str, StateSample] = {}
        self._stop = threading.Event()
        self._closed = False
        #: datagrams on the command socket from an address no link registered
        self.unrouted_datagrams = 0
        #: state packets that could not be decoded or parsed
        self.malformed_states = 0
        #: state packets parsed successfully
        self.state_packets = 0

        self._cmd_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._state_sock: socket.socket | None = None
        try:
            self._cmd_sock.bind((local_address, command_port))
            self._cmd_sock.setblocking(False)
            if state_port is not None:
                self._state_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._state_sock.bind((local_address, state_port))
                self._state_sock.setblocking(False)
        except OSError:
            self._cmd_sock.close()
            if self._state_sock is not None:
                self._state_sock.close()
            raise
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._cmd_sock, selectors.EVENT_READ, "cmd")
        if self._state_sock is not None:
            self._selector.register(self._state_sock, selectors.EVENT_READ, "state")
        self._thread = threading.Thread(
            target=self._receive_loop, name="tello-swarm-rx", daemon=True
        )
        self._thread.start()
        logger.info(
            "tello swarm socket: commands on %s, state on %s",
            self.command_address,
            self.state_address,
        )

    # -- properties ---------------------------------------------------------------------------

    @property
    def command_address(self) -> Address:
        """The bound local (ip, port) of the command socket."""
        return self._cmd_sock.getsockname()

    @property
    def state_address(self) -> Address | None:
        """The bound local (ip, port) of the state socket, ``None`` when disabled."""
        return None if self._state_sock is None else self._state_sock.getsockname()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- routing ------------------------------------------------------------------------------

    def register(self, drone: Address) -> queue.Queue[tuple[float, bytes]]:
        """Create the reply queue of the drone at ``drone = (ip, port)``.

        Items are ``(arrival monotonic time, raw bytes)``. Raises ``ValueError`` if the address
        is already registered.
        """
        drone = (normalise_ip(drone[0]), int(drone[1]))
        with self._lock:
            if self._closed:
                raise LinkError("swarm socket is closed")
            if drone in self._routes:
                raise ValueError(f"a link for {drone} is already registered")
            q: queue.Queue[tuple[float, bytes]] = queue.Queue(maxsize=self._queue_size)
            self._routes[drone] = q
        return q

    def unregister(self, drone: Address) -> None:
        """Forget a drone's reply queue (idempotent)."""
        with self._lock:
            self._routes.pop((normalise_ip(drone[0]), int(drone[1])), None)

    def send(self, data: bytes, drone: Address) -> None:
        """Send one datagram from the command socket; raises :class:`LinkError` on failure."""
        if self._closed:
            raise LinkError("swarm socket is closed")
        try:
            self._cmd_sock.sendto(data, drone)
        except OSError as exc:  # includes BlockingIOError (send buffer full)
            raise LinkError(f"sendto {drone} failed: {exc}") from exc

    def state(self, ip: str) -> StateSample | None:
        """Latest parsed state packet from ``ip``, or ``None`` if none arrived yet."""
        with self._lock:
            return self._states.get(ip)

    def link(self, ip: str, port: int = TELLO_COMMAND_PORT, **kwargs: Any) -> TelloLink:
        """A :class:`TelloLink` to ``ip:port`` that uses this socket (kwargs go to the link)."""
        from resform.deployment.tello import TelloLink  # the link builds on this module

        return TelloLink(ip, port, swarm=self, **kwargs)

    # -- receiver -----------------------------------------------------------------------------

    def _route(self, src: Address, data: bytes, now: float) -> None:
        with self._lock:
            q = self._routes.get(src)
            if q is None:
                same_ip = [a for a in self._routes if a[0] == src[0]]
                if len(same_ip) == 1:
                    q = self._routes[same_ip[0]]
            if q is None:
                self.unrouted_datagrams += 1
        if q is None:
            logger.debug("dropping datagram from unregistered %s: %r", src, data[:64])
            return
        while True:
            try:
                q.put_nowait((now, data))
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    q.get_nowait()

    def _handle_state(self, src: Address, data: bytes, now: float) -> None:
        text = decode_datagram(data)
        values = None if text is None else parse_state(text)
        with self._lock:
            if values is None:
                self.malformed_states += 1
            else:
                self.state_packets += 1
                self._states[src[0]] = StateSample(now, values)
        if values is None:
            logger.debug("malformed state packet from %s: %r", src, data[:64])

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                events = self._selector.select(timeout=0.1)
            except (OSError, ValueError):  # selector closed under us
                break
            for key, _ in events:
                sock: socket.socket = key.fileobj  # type: ignore[assignment]
                try:
                    data, src = sock.recvfrom(self._recv_size)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as exc:  # e.g. ICMP errors; never fatal
                    if self._stop.is_set():
                        return
                    logger.debug("recvfrom error on %s socket: %s", key.data, exc)
                    continue
                now = time.monotonic()
                if key.data == "cmd":
                    self._route(src, data, now)
                else:
                    self._handle_state(src, data, now)

    # -- lifetime -----------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the receiver thread and close the sockets (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._routes.clear()
        self._stop.set()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self._selector.close()
        self._cmd_sock.close()
        if self._state_sock is not None:
            self._state_sock.close()
        logger.info("tello swarm socket closed")

    def __enter__(self) -> TelloSwarmSocket:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
