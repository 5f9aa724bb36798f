"""Ray for the commands that spread work (``resform sweep --ray``, ``resform table --ray``).

Ray is the optional extra ``resform[ray]``: this module imports it only inside the
functions below, and only when a command was given ``--ray`` (``resform.cli`` and every
module it imports at start-up never import Ray).

``--ray local`` starts a private local Ray instance (even if another one runs on the
machine) and stops it at the end; ``--ray ADDRESS`` joins a running cluster and leaves it
running. A process already connected to Ray (a library caller, the tests) keeps its
connection: the command uses it and leaves it open.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

#: Tune's console output kept down (its per-trial result files go to the scratch
#: directory DIR/tune; a trial's record is its run directory).
_QUIET_ENV = {"RAY_AIR_NEW_OUTPUT": "0"}


class RayUnavailableError(RuntimeError):
    """``--ray`` was given but Ray (the ``resform[ray]`` extra) is not installed."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayUnavailableError("--ray needs Ray: pip install 'resform[ray]'") from None
    return ray


@contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """Connect to Ray for the duration of a command; yields the ``ray`` module (``None``,
    importing nothing, when ``address`` is ``None``)."""
    if address is None:
        yield None
        return
    for k, v in _QUIET_ENV.items():
        os.environ.setdefault(k, v)
    ray = import_ray()
    if ray.is_initialized():  # the caller's connection: use it, leave it open
        yield ray
        return
    if address == "local":
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False,
                 logging_level=logging.WARNING, log_to_driver=False)
    else:
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _with_threads(fn: Callable[..., Any], threads: int, args: tuple) -> Any:
    """Run ``fn(*args)`` with ``threads`` torch intra-op threads (Ray's workers start with
    ``OMP_NUM_THREADS=1``; the driver's count keeps results bitwise equal to a local run)."""
    import torch

    from resform.allocator import tune_malloc

    tune_malloc()
    torch.set_num_threads(threads)
    return fn(*args)


def ray_map(fn: Callable[..., Any], jobs: Sequence[tuple], *, threads: int | None = None,
            on_done: Callable[[int], None] | None = None) -> list[Any]:
    """``[fn(*job) for job in jobs]``, each job a Ray task (1 CPU) with ``threads`` torch
    threads (default: the driver's); results in the order of ``jobs``. ``on_done(i)`` is
    called as job ``i`` finishes. A job's exception is re-raised as itself."""
    ray = import_ray()
    import torch

    threads = threads or torch.get_num_threads()
    task = ray.remote(num_cpus=1)(_with_threads)
    refs = [task.remote(fn, threads, tuple(job)) for job in jobs]
    index = {ref: i for i, ref in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    waiting = list(refs)
    try:
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            i = index[ready[0]]
            results[i] = ray.get(ready[0])
            if on_done is not None:
                on_done(i)
    except ray.exceptions.RayTaskError as exc:
        for ref in waiting:
            ray.cancel(ref)
        cause = getattr(exc, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    return results
