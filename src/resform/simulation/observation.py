"""Sensing, the DoS rule and the dual-mode policy observation (one implementation).

The simulator and the flight runtime both call these functions, so what a policy sees in
flight is exactly what it saw in training. Everything is batched, batch first, drones as a
tensor axis; agent 0 is the leader, agents 1..F the followers.

Two layers:

* :func:`measure` returns :class:`Measurements`: what each follower physically has, its
  own velocity, the leader link (relative position, velocity and acceleration of the
  leader; zero when jammed, eq. "dos") and its range-sensed neighbours (always sensed;
  the classical controllers use these directly).
* :func:`policy_observation` turns measurements into the learned policy's input: the
  normal observation ``o1`` and the padded neighbour buffer ``o2`` with its mask, with
  the paper's dual mode (the buffer is zero and masked while the leader link is up).

Observation layout (ENU world frame, SI units), for follower i with slot offset p*_1i:

``o1`` (``OBS_SELF_DIM`` = 10):
    [0:3]  v_i                          own velocity (m/s), own sensing, never blanked
    [3:6]  l_i (p_i - p_1 - p*_1i)      slot error over the leader link (m)
    [6:9]  l_i v_1                      leader velocity over the link (m/s)
    [9]    l_i                          1 if the leader link is up, 0 if jammed

``o2`` (``[N_max, OBS_NBR_DIM]`` = ``[N_max, 6]``), neighbour j in range d_c, nearest first:
    [0:3]  (p_i - p_j) - (p*_1i - p*_1j)  displacement error against the desired
                                          displacement (m); equals the slot error of i when
                                          j holds its own slot
    [3:6]  v_j                            neighbour velocity (m/s)
    rows beyond the neighbour count are zero and ``mask`` is False there; with the
    dual mode on, every row is zero and masked while the leader link is up.

The leader counts as a sensed neighbour (p*_11 = 0) when it is within d_c: sensing is
not the jammed link.

Array types: every function is written against the Python array API standard through
``array_api_compat``, so it takes torch tensors (the simulator, training, and the
compiled fast path) or NumPy arrays (the flight runtime, which runs without torch) and
returns the same kind. One implementation, two array libraries; the tests check that both
give the same values.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

from array_api_compat import array_namespace, device

OBS_SELF_DIM = 10
OBS_NBR_DIM = 6

Array = Any  # a torch.Tensor or a numpy.ndarray (any array-API array)


class Measurements(NamedTuple):
    """What each follower has at one instant.

    Shapes (B batch, F followers, M = N_max):
        ego_vel ``[B, F, 3]``; link_up ``[B, F]`` bool;
        leader_rel ``[B, F, 3]`` (p_i - p_1, zero when jammed); leader_vel, leader_acc
        ``[B, F, 3]`` (zero when jammed); nbr_rel ``[B, F, M, 3]`` (p_j - p_i);
        nbr_vel ``[B, F, M, 3]``; nbr_offset ``[B, F, M, 3]`` (p*_1j - p*_1i);
        nbr_mask ``[B, F, M]`` bool; nbr_index ``[B, F, M]`` int64 agent ids (0 = leader,
        -1 for padding); offsets ``[F, 3]`` the followers' own slots p*_1i;
        messages_ok ``[B, F]`` bool, False where an attacker with ``jam_messages`` cuts the
        follower's inter-follower messages (``None``: every message gets through, e.g. in
        the flight runtime, which has no message link).
    """

    ego_vel: Array
    link_up: Array
    leader_rel: Array
    leader_vel: Array
    leader_acc: Array
    nbr_rel: Array
    nbr_vel: Array
    nbr_offset: Array
    nbr_mask: Array
    nbr_index: Array
    offsets: Array
    messages_ok: Array | None = None


class PolicyObservation(NamedTuple):
    """The learned policy's input. Shapes: self ``[B, F, 10]``, nbr ``[B, F, M, 6]``,
    mask ``[B, F, M]`` bool."""

    self_obs: Array
    nbr_obs: Array
    nbr_mask: Array


def _torch_namespace() -> Any:
    import array_api_compat.torch as xp  # noqa: PLC0415 - only when no array says which

    return xp


def under_attack(
    follower_pos: Array,
    attacker_pos: Array,
    attacker_range: Array,
    attacker_targets: Array,
) -> Array:
    """Eq. "dos": follower a is jammed when ``||p_a - p_DoS|| <= kappa`` (boundary inclusive)
    for some attacker that targets it.

    Shapes:
        follower_pos ``[B, F, 3]``; attacker_pos ``[B, A, 3]``; attacker_range ``[A]``;
        attacker_targets ``[A, F]`` or per environment ``[B, A, F]`` bool.
        Returns ``[B, F]`` bool.
    """
    xp = array_namespace(follower_pos)
    if attacker_pos.shape[-2] == 0:
        return xp.zeros(follower_pos.shape[:-1], dtype=xp.bool, device=device(follower_pos))
    diff = follower_pos[:, :, None, :] - attacker_pos[:, None, :, :]
    d = xp.linalg.vector_norm(diff, axis=-1)
    hit = (d <= attacker_range) & attacker_targets.mT  # [B, F, A]
    return xp.any(hit, axis=-1)


def noisy(value: Array, standard_normal: Array | None, sigma: float) -> Array:
    """A measurement with Gaussian noise (``[sensing]``): ``value + sigma z``.

    ``standard_normal`` ``z`` (same shape as ``value``, or broadcastable) comes from the
    caller's generator: the simulator's counter-based one (seeded per environment and
    step, :mod:`resform.simulation.rng`), or NumPy's in a flight test; with ``sigma = 0``
    the value itself, untouched."""
    if not sigma or standard_normal is None:
        return value
    return value + sigma * standard_normal


def pairwise_distance(pos: Array) -> Array:
    """``[B, N, 3] -> [B, N, N]`` Euclidean distances (exact zeros on the diagonal)."""
    xp = array_namespace(pos)
    return xp.linalg.vector_norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)


def follower_self_mask(n_followers: int, device: Any = None, xp: Any = None) -> Array:
    """``[F, N]`` bool, True where column j is follower row i itself (``j == i + 1``).

    ``xp`` is the array namespace (default torch, through ``array_api_compat``).
    """
    xp = xp if xp is not None else _torch_namespace()
    rows = xp.arange(n_followers, device=device)
    cols = xp.arange(n_followers + 1, device=device)
    return cols[None, :] == rows[:, None] + 1


SELECT_METHODS = ("sort", "topk", "network")


@functools.cache
def sorting_network(n: int, n_keep: int) -> tuple[tuple[int, int], ...]:
    """The compare-exchange pairs ``(a, b)``, ``a < b``, of Batcher's odd-even merge sort of
    ``n`` items, keeping only those that decide the first ``n_keep`` outputs.

    Applied in order (each pair puts the smaller item at ``a``), they sort any input, so
    positions ``0..n_keep-1`` then hold the ``n_keep`` smallest in order. Built for the next
    power of two and cut to ``n`` (an item beyond ``n`` would be larger than all, so its
    comparators never swap); then, walking back from the end, a pair is kept only if one
    of its positions is still needed. Pairs for n = 7: 16; 13: 48 (42 for 6 kept); 26: 147
    (113 for 6 kept).
    """
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    needed, kept = set(range(n_keep)), []
    for a, b in reversed(pairs):
        if a in needed or b in needed:
            kept.append((a, b))
            needed |= {a, b}
    return tuple(reversed(kept))


def select_nearest(
    d_f: Array, in_range: Array, n_max: int, method: str = "sort"
) -> tuple[Array, Array]:
    """The nearest ``n_max`` in-range candidates of each follower, nearest first; equal
    distances in agent-id order.

    Args:
        d_f: ``[B, F, N]`` distances from each follower to every drone.
        in_range: ``[B, F, N]`` bool, the candidates (in range and not oneself).
        n_max: slots to fill (at most N).
        method: how, all three giving the same result:
            ``"sort"`` (default): stable argsort of the distances, out-of-range set to inf,
            cut to ``n_max``;
            ``"topk"`` (torch only): ``torch.topk`` (cheaper when ``n_max`` << N; its order
            among equal distances is not defined, so ties are not id-ordered with it);
            ``"network"``: a sorting network (:func:`sorting_network`) over the N
            candidates' (distance, id) pairs, unrolled into elementwise ``where`` calls on
            ``[B, F]`` tensors: no sort call and no data-dependent branch, so
            ``torch.compile`` fuses it into one loop over the followers. The fastest
            compiled on a CPU (``benchmarks/select_nearest.py``); run eagerly, the unrolled
            comparators are one small kernel each, so the eager step keeps ``"sort"``.

    Returns:
        ``near_idx`` ``[B, F, n_max]`` int64 agent ids, each in ``[0, N)`` (arbitrary where
        masked) and ``mask`` ``[B, F, n_max]`` bool, True for filled slots (the in-range
        count, front-filled).
    """
    xp = array_namespace(d_f)
    dev = device(d_f)
    slots = xp.arange(n_max, device=dev)
    count = xp.sum(xp.astype(in_range, xp.int64), axis=-1, keepdims=True)
    mask = slots < count
    if method == "sort":
        key = xp.where(in_range, d_f, xp.inf)
        near_idx = xp.argsort(key, axis=-1, stable=True)[..., :n_max]
        return near_idx, mask
    if method == "topk":
        import torch  # noqa: PLC0415 - a torch-only variant

        key = torch.where(in_range, d_f, float("inf"))
        near_idx = torch.topk(key, n_max, dim=-1, largest=False, sorted=True).indices
        return near_idx, mask
    if method != "network":
        raise ValueError(f"select_nearest: unknown method {method!r}, expected one of "
                         f"{SELECT_METHODS}")
    N = d_f.shape[-1]
    # Out of range sorts last; a finite sentinel (compiled code may assume finite math).
    key = xp.where(in_range, d_f, xp.finfo(d_f.dtype).max)
    keys = [key[..., k] for k in range(N)]
    ids = [xp.full(key.shape[:-1], k, dtype=xp.int64, device=dev) for k in range(N)]
    for a, b in sorting_network(N, n_max):
        # (distance, id) order: a strict total order, so the result is the stable sort's.
        swap = (keys[b] < keys[a]) | ((keys[b] == keys[a]) & (ids[b] < ids[a]))
        keys[a], keys[b] = xp.where(swap, keys[b], keys[a]), xp.where(swap, keys[a], keys[b])
        ids[a], ids[b] = xp.where(swap, ids[b], ids[a]), xp.where(swap, ids[a], ids[b])
    return xp.stack(ids[:n_max], axis=-1), mask


def measure(
    pos: Array,
    vel: Array,
    leader_acc: Array,
    link_up: Array,
    offsets_all: Array,
    comm_range: float,
    n_max: int,
    dist: Array | None = None,
    self_mask: Array | None = None,
    select: str = "sort",
) -> Measurements:
    """Build every follower's measurements.

    Args:
        pos, vel: ``[B, N, 3]`` all drones, leader first.
        leader_acc: ``[B, 3]`` the leader's current acceleration (broadcast over the link).
        link_up: ``[B, F]`` bool, False where the follower is jammed.
        offsets_all: ``[N, 3]`` desired offsets from the leader, row 0 zeros (the leader).
        comm_range: neighbour range d_c (m), inclusive.
        n_max: neighbour buffer size; when more are in range, the nearest are kept.
        dist: optional precomputed ``[B, N, N]`` distances.
        self_mask: optional precomputed ``[F, N]`` bool, True at column ``i + 1`` of row
            ``i`` (a follower is not its own neighbour); built here when omitted.
        select: how the nearest ``n_max`` are chosen, see :func:`select_nearest`. All
            methods give the same neighbours in the same order (up to exact distance ties).
    """
    xp = array_namespace(pos)
    dev = device(pos)
    B, N, _ = pos.shape
    F = N - 1
    if dist is None:
        dist = pairwise_distance(pos)
    # Followers' rows; candidates are every drone except oneself.
    d_f = dist[:, 1:, :]  # [B, F, N]
    if self_mask is None:
        self_mask = follower_self_mask(F, dev, xp)
    in_range = (d_f <= comm_range) & ~self_mask
    near_idx, mask = select_nearest(d_f, in_range, n_max, select)

    # Gathers by plain integer-array indexing: every id is a valid row, so the compiled
    # loads need no index wrapping (take_along_axis costs ~2x more there, measured), and
    # the empty slots are zeroed by a where (not a product: no NaN leaks from a drone
    # out of range).
    b_ix = xp.arange(B, device=dev)[:, None, None]
    f_ix = xp.arange(F, device=dev)[None, :, None]
    m3 = mask[..., None]
    zero = xp.zeros((), dtype=pos.dtype, device=dev)
    offsets = offsets_all[1:, :]
    p_i = pos[:, 1:, :]
    nbr_rel = xp.where(m3, pos[b_ix, near_idx] - p_i[:, :, None, :], zero)
    nbr_vel = xp.where(m3, vel[b_ix, near_idx], zero)
    rel_off = offsets_all[None, :, :] - offsets[:, None, :]  # [F, N, 3] p*_1j - p*_1i
    nbr_offset = xp.where(m3, rel_off[f_ix, near_idx], zero)
    nbr_index = xp.where(mask, near_idx, -1)

    l3 = xp.astype(link_up[..., None], pos.dtype)
    leader_rel = (p_i - pos[:, :1, :]) * l3
    leader_vel = vel[:, :1, :] * l3
    leader_acc_f = leader_acc[:, None, :] * l3
    return Measurements(
        ego_vel=vel[:, 1:, :],
        link_up=link_up,
        leader_rel=leader_rel,
        leader_vel=leader_vel,
        leader_acc=leader_acc_f,
        nbr_rel=nbr_rel,
        nbr_vel=nbr_vel,
        nbr_offset=nbr_offset,
        nbr_mask=mask,
        nbr_index=nbr_index,
        offsets=offsets,
    )


def policy_observation(meas: Measurements, dual_mode: bool = True) -> PolicyObservation:
    """The dual-mode observation of the module docstring, from :class:`Measurements`."""
    xp = array_namespace(meas.ego_vel)
    dtype = meas.ego_vel.dtype
    link = xp.astype(meas.link_up[..., None], dtype)  # [B, F, 1]
    slot_err = (meas.leader_rel - meas.offsets) * link
    self_obs = xp.concat([meas.ego_vel, slot_err, meas.leader_vel * link, link], axis=-1)
    mask = meas.nbr_mask
    if dual_mode:
        mask = mask & ~meas.link_up[..., None]
    m = xp.astype(mask[..., None], meas.nbr_rel.dtype)
    nbr_err = meas.nbr_offset - meas.nbr_rel  # (p_i - p_j) - (p*_i - p*_j)
    # Masked before the concat (same values): compiled, the concat writes the output
    # directly.
    nbr = xp.concat([nbr_err * m, meas.nbr_vel * m], axis=-1)
    return PolicyObservation(self_obs, nbr, mask)
