"""Leader-motion memory: the last leader-link sample, dead-reckoned through a jamming.

A follower that loses the leader link keeps what the link last told it (its position
relative to the leader, the leader's velocity and turn rate) and carries it forward with
a constant-turn-rate (CTR) model of the leader and its own measured velocity, so that it
extrapolates the leader's motion instead of forgetting it. One implementation serves the
learning-free ``pred-displacement`` controller (:mod:`resform.control.classical`), the
learned policies' memory columns (``PPOConfig.memory``), and the flight runtime (NumPy,
no torch), like :mod:`resform.simulation.observation`, through the array API.

The model, per control step ``dt`` while jammed (the turn rate is fixed at the sample)::

    omega = v_1 x a_1 / |v_1|^2          (zero for a leader slower than 0.1 m/s)
    v_1  <- Rodrigues(omega dt) v_1      (speed kept, heading turned)
    a_1   = omega x v_1                  (the centripetal acceleration of that turn)
    r    <- r + (v_i - v_1) dt           (trapezoid over the step; r = p_i - p_1)

The follower's own velocity ``v_i`` is its own sensing, which the jammer does not cut.
With the link up, the memory is the sample itself (age 0). A follower that has had no
sample yet knows nothing (``known`` False).

Shapes (B environments, F followers): ``rel``, ``vel``, ``omega``, ``ego_vel``, ``acc``
``[B, F, 3]``; ``age`` ``[B, F]`` (s since the last sample); ``known`` ``[B, F]`` bool.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from array_api_compat import array_namespace, device

from resform.simulation.observation import Measurements

Array = Any

#: Columns the memory adds to o1 (``docs/observation.md``): remembered slot error (3),
#: remembered leader velocity (3), age feature (1).
MEMORY_DIM = 7
#: Columns ``leader_acc`` adds after the memory's (``PPOConfig.leader_acc``): the leader
#: acceleration (:func:`acceleration`).
ACC_DIM = 3
#: The age feature is ``age / (age + AGE_SCALE)``: 0 for a fresh sample, 0.5 at
#: ``AGE_SCALE`` seconds, below 1 at any age; exactly 1 means "no sample yet".
AGE_SCALE = 5.0
#: Below this leader speed (m/s) the turn rate is taken as zero.
MIN_TURN_SPEED = 0.1
#: Where a learned policy's memory columns come from (``PPOConfig.memory_source``):
#: ``own`` (:func:`update`), ``relay`` (then :func:`relay`), and ``relay-law``: the relay,
#: with the columns exactly what ``relay-reference``'s law flies on (:func:`columns`,
#: :func:`acceleration`); ``relay-sensed-law``: as ``relay-law``, with the relay trusting
#: the range-sensed leader over the link (``trust = "sensed"``) and o1's link fields
#: replaced by that trusted estimate (:func:`with_memory`), as ``relay-sensed`` flies on.
MEMORY_SOURCES = ("own", "relay", "relay-law", "relay-sensed-law")
#: The sources whose columns are the relay law's exact inputs (:func:`columns`).
LAW_SOURCES = ("relay-law", "relay-sensed-law")
#: What :func:`relay` trusts first: the leader link, or the leader sensed by range.
TRUSTS = ("link", "sensed")


class LeaderMemory(NamedTuple):
    """What each follower remembers of the leader; shapes in the module docstring."""

    rel: Array
    vel: Array
    omega: Array
    ego_vel: Array
    age: Array
    known: Array
    #: The leader acceleration the follower flies on: the link sample's where linked, the
    #: one :func:`relay` handed over where it took a neighbour's estimate, else the
    #: remembered turn's centripetal one (:func:`centripetal`).
    acc: Array


def cross(a: Array, b: Array) -> Array:
    """``a x b`` over the last axis (array API; ``[..., 3]``)."""
    xp = array_namespace(a)
    a0, a1, a2 = a[..., 0:1], a[..., 1:2], a[..., 2:3]
    b0, b1, b2 = b[..., 0:1], b[..., 1:2], b[..., 2:3]
    return xp.concat([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def turn_rate(vel: Array, acc: Array) -> Array:
    """``omega = v x a / |v|^2`` ``[..., 3]`` (rad/s), zero where ``|v| < 0.1`` m/s."""
    xp = array_namespace(vel)
    v2 = xp.sum(vel * vel, axis=-1, keepdims=True)
    floor = MIN_TURN_SPEED ** 2
    return xp.where(v2 > floor, cross(vel, acc) / xp.clip(v2, min=floor), xp.zeros_like(vel))


def centripetal(mem: LeaderMemory) -> Array:
    """The remembered leader acceleration ``omega x v_1`` ``[B, F, 3]``."""
    return cross(mem.omega, mem.vel)


def empty(meas: Measurements) -> LeaderMemory:
    """A memory with nothing in it, shaped like ``meas`` (every follower ``known`` False)."""
    xp = array_namespace(meas.ego_vel)
    z = xp.zeros_like(meas.ego_vel)
    return LeaderMemory(z, z, z, z, xp.zeros(meas.link_up.shape, dtype=meas.ego_vel.dtype,
                                             device=device(meas.ego_vel)),
                        xp.zeros_like(meas.link_up), z)


def _propagate(mem: LeaderMemory, ego_vel: Array, dt: float) -> tuple[Array, Array]:
    xp = array_namespace(ego_vel)
    w = mem.omega
    rate = xp.linalg.vector_norm(w, axis=-1, keepdims=True)
    k = w / xp.clip(rate, min=1e-9)
    th = rate * dt
    v = mem.vel  # omega is normal to v, so Rodrigues loses its k (k . v) term
    v_new = v * xp.cos(th) + cross(k, v) * xp.sin(th)
    rel = mem.rel + 0.5 * ((ego_vel + mem.ego_vel) - (v + v_new)) * dt
    return rel, v_new


def update(mem: LeaderMemory | None, meas: Measurements, dt: float) -> LeaderMemory:
    """The memory one step ``dt`` later, given this step's measurements: the link sample
    where the link is up, the carried one where it is down. ``mem = None``: from empty."""
    xp = array_namespace(meas.ego_vel)
    if mem is None or mem.rel.shape != meas.leader_rel.shape:
        mem = empty(meas)
    link = meas.link_up[..., None]
    rel, vel = _propagate(mem, meas.ego_vel, dt)
    omega = turn_rate(meas.leader_vel, meas.leader_acc)
    new = LeaderMemory(
        rel=xp.where(link, meas.leader_rel, rel),
        vel=xp.where(link, meas.leader_vel, vel),
        omega=xp.where(link, omega, mem.omega),
        ego_vel=meas.ego_vel,
        age=xp.where(meas.link_up, xp.zeros_like(mem.age), mem.age + dt),
        known=mem.known | meas.link_up,
        acc=mem.acc,
    )
    return new._replace(acc=xp.where(link, meas.leader_acc, centripetal(new)))


def select_rows(where: Array, a: LeaderMemory, b: LeaderMemory) -> LeaderMemory:
    """Per environment, ``a`` where ``where`` ``[B]`` is True, else ``b`` (a trainer's
    re-spawned environments take a fresh memory, the others keep theirs)."""
    xp = array_namespace(a.rel)
    return LeaderMemory(*(xp.where(xp.reshape(where, (-1,) + (1,) * (x.ndim - 1)), x, y)
                          for x, y in zip(a, b, strict=True)))


def _check_source(source: str) -> None:
    if source not in MEMORY_SOURCES:
        raise ValueError(f"memory source must be one of {MEMORY_SOURCES}, not {source!r}")


def columns(mem: LeaderMemory, offsets: Array, source: str = "own") -> Array:
    """The memory columns of o1 ``[B, F, 7]``: remembered slot error ``r - p*_1i``,
    remembered leader velocity, and the age feature ``age / (age + 5 s)``; zeros and age
    feature 1 for a follower with no sample yet. With the link up they equal the link
    fields (o1[3:9]) and age 0. ``source = "relay-law"``: a follower with no sample yet
    has the slot error of the blanked link, ``-p*_1i`` (its law's pull towards the
    offset, which flies it out of a jammer's range, as the classical laws do)."""
    _check_source(source)
    xp = array_namespace(mem.rel)
    k3 = xp.astype(mem.known[..., None], mem.rel.dtype)
    age = xp.where(mem.known, mem.age / (mem.age + AGE_SCALE), xp.ones_like(mem.age))
    err = mem.rel * k3 - offsets if source in LAW_SOURCES else (mem.rel - offsets) * k3
    return xp.concat([err, mem.vel * k3, age[..., None]], axis=-1)


def acceleration(mem: LeaderMemory, meas: Measurements, source: str = "own") -> Array:
    """The leader acceleration a follower knows ``[B, F, 3]``: the link sample's where the
    link is up, else the remembered turn's centripetal one (:func:`centripetal`; after
    :func:`relay`, the turn of the estimate relayed to it). ``source = "relay-law"``: the
    one :func:`relay` hands over (``mem.acc``: a linked neighbour's link sample, with its
    tangential part), as ``relay-reference`` flies on. It is the displacement law's
    feed-forward term, which o1 does not carry."""
    _check_source(source)
    if source in LAW_SOURCES:
        return mem.acc
    xp = array_namespace(mem.rel)
    return xp.where(meas.link_up[..., None], meas.leader_acc, centripetal(mem))


def observe(mem: LeaderMemory | None, meas: Measurements, self_obs: Array, dt: float,
            source: str = "own", leader_acc: bool = False) -> tuple[LeaderMemory, Array]:
    """One step of a learned policy's memory and its o1: :func:`remember`, then o1 with the
    memory columns (and with ``leader_acc`` the acceleration's, :func:`acceleration`), as
    the evaluation controller and the flight runtime feed a memory policy. Returns the new
    memory and o1 ``[B, F, 17]`` (``[B, F, 20]``)."""
    mem = remember(mem, meas, dt, source)
    acc = acceleration(mem, meas, source) if leader_acc else None
    return mem, with_memory(self_obs, mem, meas.offsets, acc, source)


def with_memory(self_obs: Array, mem: LeaderMemory, offsets: Array,
                leader_acc: Array | None = None, source: str = "own") -> Array:
    """o1 ``[B, F, 10]`` with the memory columns appended: ``[B, F, 17]``, and after them
    ``leader_acc`` ``[B, F, 3]`` when given (:func:`acceleration`): ``[B, F, 20]``.
    ``source = "relay-sensed-law"``: a linked follower's link fields (o1[3:9]) are the
    trusted estimate's (the memory's first six columns; equal to the link's, to float
    rounding, unless a range-sensed leader says otherwise), so a spoofed link's position
    and velocity reach no input (its acceleration, which sensing does not measure, does)."""
    xp = array_namespace(self_obs)
    cols = columns(mem, offsets, source)
    if source == "relay-sensed-law":
        link = self_obs[..., 9:10]  # the link flag: 1 linked, 0 jammed (fields zero)
        self_obs = xp.concat([self_obs[..., 0:3], cols[..., 0:6] * link, link], axis=-1)
    parts = [self_obs, cols]
    if leader_acc is not None:
        parts.append(xp.astype(leader_acc, self_obs.dtype))
    return xp.concat(parts, axis=-1)


#: Message rounds per control step of :func:`relay`: a leader estimate travels at most this
#: many hops per decision (the swarms tested are at most five hops deep).
RELAY_HOPS = 3
#: Seconds added to an estimate's age per hop, so that of two equally fresh estimates the
#: nearer source wins (each hop adds a relative-position measurement's noise).
HOP_AGE = 1e-3


def _at_followers(x: Array, idx: Array) -> Array:
    """Per-follower values ``x`` ``[B, F]`` or ``[B, F, 3]`` at follower indices ``idx``
    ``[B, F, M]`` or ``[B, F]``: shape ``idx.shape`` (+ ``[3]``)."""
    xp = array_namespace(x)
    B = x.shape[0]
    flat = xp.reshape(idx, (B, -1))
    if x.ndim == 3:
        flat = xp.broadcast_to(flat[..., None], (*flat.shape, x.shape[2]))
    got = xp.take_along_axis(x, flat, axis=1)
    return xp.reshape(got, (*idx.shape, *x.shape[2:]))


def relay(mem: LeaderMemory, meas: Measurements, hops: int = RELAY_HOPS,
          trust: str = "link") -> LeaderMemory:
    """Leader estimates passed between followers over their messages (multi-hop).

    Every follower j sends what it knows of the leader (``r_j = p_j - p_1``, ``v_1``, its
    acceleration and turn rate) and how old it is. A follower i that senses j (j is in its
    neighbour buffer) can turn it into its own, ``r_i = r_j - (p_j - p_i)``, exact up to the
    sensing, when both their messages get through (``meas.messages_ok``; ``None``: all do).
    Per round it keeps the freshest of its own and its neighbours' estimates (age plus
    ``HOP_AGE`` per hop); ``hops`` rounds let an estimate travel that many hops. A follower
    that senses the leader itself has the exact relative position and velocity by sensing
    alone (age 0; the turn rate stays its own). Linked followers keep their link sample
    (age 0, the freshest there is). The leader acceleration sent is the link's where linked,
    else the remembered turn's centripetal one (:func:`centripetal`). Array API: the
    simulator's controllers and trainer run it on torch, the flight runtime on NumPy.

    ``trust = "sensed"`` (ours, against spoofing): the leader sensed by range is geometry,
    the link is radio that a spoofer can forge. After the relay above, every follower that
    a chain of sensed followers connects to the leader this step (:func:`sensed_chain`)
    takes the chain's relative position and velocity, linked or not; its acceleration,
    turn rate and the rest stay the relay's (a replay spoofer forges the link's
    acceleration too, and that stays). Without spoofing the chain and the link agree to
    float rounding (the same sensed positions telescope along it), so only a forged link
    changes what a follower flies on.

    Shapes: ``mem`` fields ``[B, F, 3]`` / ``[B, F]``; returns the relayed memory, its
    ``acc`` the leader acceleration to fly on ``[B, F, 3]``.
    """
    if trust not in TRUSTS:
        raise ValueError(f"relay trust must be one of {TRUSTS}, not {trust!r}")
    if trust == "sensed":
        mem = relay(mem, meas, hops)
        xp = array_namespace(mem.rel)
        rel, vel, _, has = sensed_chain(meas, hops)
        h3 = has[..., None]
        # age and known need no change: the relay above found the same chains (the same
        # messages and rounds), so where one exists the age is already its hops' HOP_AGE
        return mem._replace(rel=xp.where(h3, rel, mem.rel), vel=xp.where(h3, vel, mem.vel))
    xp = array_namespace(mem.rel)
    B, F, M = meas.nbr_mask.shape
    if not bool(xp.any(~meas.link_up)):  # everyone linked: nothing to relay (flight's fast path)
        return mem
    lead = meas.nbr_mask & (meas.nbr_index == 0)  # [B, F, M]
    l3 = xp.astype(lead[..., None], mem.rel.dtype)
    senses = xp.any(lead, axis=-1) & ~meas.link_up
    s3 = senses[..., None]
    mem = mem._replace(rel=xp.where(s3, -xp.sum(l3 * meas.nbr_rel, axis=2), mem.rel),
                       vel=xp.where(s3, xp.sum(l3 * meas.nbr_vel, axis=2), mem.vel),
                       age=xp.where(senses, xp.zeros_like(mem.age), mem.age),
                       known=mem.known | senses)
    acc = xp.where(meas.link_up[..., None], meas.leader_acc, centripetal(mem))
    talk, j = _talk(meas)
    inf = xp.full_like(mem.age, math.inf)
    for _ in range(hops):
        age_j = xp.where(talk & _at_followers(mem.known, j), _at_followers(mem.age, j) + HOP_AGE,
                         inf[..., None])
        best = xp.argmin(age_j, axis=-1)[..., None]  # [B, F, 1]
        best_age = xp.take_along_axis(age_j, best, axis=-1)[..., 0]
        take = best_age < xp.where(mem.known, mem.age, inf)
        if not bool(xp.any(take)):  # nothing fresher anywhere: later rounds change nothing
            break
        src = xp.take_along_axis(j, best, axis=-1)[..., 0]  # [B, F]
        slot = xp.broadcast_to(best[..., None], (B, F, 1, 3))
        rel_ij = xp.take_along_axis(meas.nbr_rel, slot, axis=2)[:, :, 0, :]
        t3 = take[..., None]
        acc = xp.where(t3, _at_followers(acc, src), acc)
        mem = mem._replace(
            rel=xp.where(t3, _at_followers(mem.rel, src) - rel_ij, mem.rel),
            vel=xp.where(t3, _at_followers(mem.vel, src), mem.vel),
            omega=xp.where(t3, _at_followers(mem.omega, src), mem.omega),
            age=xp.where(take, best_age, mem.age), known=mem.known | take)
    return mem._replace(acc=acc)


def contradicted(mem: LeaderMemory, meas: Measurements, threshold: float) -> Array:
    """``[B, F]`` bool: the linked followers whose link's relative position is more than
    ``threshold`` (m) from the estimate ``mem`` holds (after :func:`relay` with ``trust =
    "sensed"``: a sensed chain overruled the link), the spoofing flags of ``relay-sensed``
    and of a policy on ``memory_source = "relay-sensed-law"``."""
    xp = array_namespace(mem.rel)
    gap = xp.linalg.vector_norm(mem.rel - meas.leader_rel, axis=-1)
    return meas.link_up & (gap > threshold)


def _talk(meas: Measurements) -> tuple[Array, Array]:
    """The neighbour slots whose messages get through both ways ``[B, F, M]`` bool, and
    each slot's follower index ``[B, F, M]`` (clipped to 0 for the leader and empty slots)."""
    xp = array_namespace(meas.ego_vel)
    ok = meas.messages_ok if meas.messages_ok is not None else xp.ones_like(meas.link_up)
    j = xp.clip(meas.nbr_index - 1, min=0)
    return meas.nbr_mask & (meas.nbr_index > 0) & ok[..., None] & _at_followers(ok, j), j


def sensed_chain(meas: Measurements, hops: int = RELAY_HOPS
                 ) -> tuple[Array, Array, Array, Array]:
    """The leader as sensed by range, passed on over the messages: no link data in it.

    A follower that senses the leader has ``r_i = p_i - p_1`` and ``v_1`` from its sensing
    (hop 0); one that senses a follower j with a chain takes ``r_j - (p_j - p_i)`` and j's
    ``v_1`` (the fewest hops wins), up to ``hops`` hops, where both their messages get
    through (``meas.messages_ok``).

    Returns ``rel`` ``[B, F, 3]``, ``vel`` ``[B, F, 3]``, the hop count ``[B, F]`` and
    whether a follower has a chain ``[B, F]`` bool (``rel``/``vel`` zero where not).
    """
    xp = array_namespace(meas.ego_vel)
    B, F, M = meas.nbr_mask.shape
    lead = meas.nbr_mask & (meas.nbr_index == 0)  # [B, F, M]
    l3 = xp.astype(lead[..., None], meas.ego_vel.dtype)
    rel = -xp.sum(l3 * meas.nbr_rel, axis=2)
    vel = xp.sum(l3 * meas.nbr_vel, axis=2)
    has = xp.any(lead, axis=-1)
    hop = xp.zeros(has.shape, dtype=meas.ego_vel.dtype, device=device(meas.ego_vel))
    talk, j = _talk(meas)
    inf = xp.full_like(hop, math.inf)
    for _ in range(hops):
        cand = xp.where(talk & _at_followers(has, j), _at_followers(hop, j) + 1.0,
                        inf[..., None])
        best = xp.argmin(cand, axis=-1)[..., None]  # [B, F, 1]
        take = ~has & (xp.take_along_axis(cand, best, axis=-1)[..., 0] < inf)
        if not bool(xp.any(take)):
            break
        src = xp.take_along_axis(j, best, axis=-1)[..., 0]  # [B, F]
        slot = xp.broadcast_to(best[..., None], (B, F, 1, 3))
        rel_ij = xp.take_along_axis(meas.nbr_rel, slot, axis=2)[:, :, 0, :]
        t3 = take[..., None]
        rel = xp.where(t3, _at_followers(rel, src) - rel_ij, rel)
        vel = xp.where(t3, _at_followers(vel, src), vel)
        hop = xp.where(take, _at_followers(hop, src) + 1.0, hop)
        has = has | take
    return rel, vel, hop, has


def remember(mem: LeaderMemory | None, meas: Measurements, dt: float,
             source: str = "own") -> LeaderMemory:
    """One step of a learned policy's memory: :func:`update`, then with ``source =
    "relay"`` or ``"relay-law"`` the neighbours' relayed estimates (:func:`relay`), with
    ``"relay-sensed-law"`` relayed trusting the range-sensed leader over the link."""
    _check_source(source)
    mem = update(mem, meas, dt)
    if source == "own":
        return mem
    return relay(mem, meas, trust="sensed" if source == "relay-sensed-law" else "link")
