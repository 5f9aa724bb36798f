"""Spoofing detection, and a guard that turns a detected spoof into a jamming.

Under false-data injection the leader link's flag stays up while its data is wrong, so a
controller that trusts the flag flies the false slot. A follower has two other views of
the leader to hold the link's against:

* **The link's own past**: the last sample, carried one step forward by the
  constant-turn-rate model of :mod:`resform.simulation.memory`. An honest link moves
  between two steps as the model predicts (to centimetres at the paper's speeds); a
  spoofer that starts or stops, or a replay that starts, makes the relative position
  ``p_i - p_1`` jump. A jump larger than ``threshold`` (on a link that was up the step
  before: a link that returns after a jamming is not compared) is either a spoof's onset
  or its end. The *neighbours* arbitrate: their view of the follower's slot error,
  ``e_nbr`` = the mean over the sensed neighbours j of ``(p_i - p_j) - (p*_1i - p*_1j)``
  (each assumed to hold its slot), is compared with the link's slot error before and
  after the jump. A jump towards ``e_nbr`` ends a spoof (the follower's *bias estimate*
  is cleared); a jump away from it, or one with no neighbour to ask, is an onset (added to
  the bias estimate). The follower is *suspected* while its bias estimate is larger than
  ``threshold``. It expires ``horizon`` seconds after the last jump. A bias that grows
  slowly (a ramp below ``threshold`` per step) makes no jump and is not seen.
* **The leader, sensed by range** (when within ``comm_range``): then the neighbour view
  ``(p_i - p_1) - p*_1i = nbr_offset - nbr_rel`` of the leader row is exact, and a link
  slot error that differs from it by more than ``threshold`` is suspected too. The
  followers' view ``e_nbr`` alone, thresholded, was measured and refuted as a detector:
  their own slot errors raise false alarms, and a guarded follower that flies on its
  neighbours drifts and raises more (docs/design.md, "Spoofing detection"); it only
  arbitrates between two hypotheses here.

What no test here can see (physics, not code): a spoofer already on when the follower's
first sample arrives, or one that starts during a jamming, leaves no jump; a slow ramp
leaves none either; and a bias common to the follower and all it senses is invisible to
relative sensing.

:class:`SpoofGuard` wraps any controller (classical or learned): a suspected follower's
link is treated as jammed (flag down, leader data blanked, as the jammer would leave it),
so the wrapped controller does what it does under jamming (its neighbours, its own
memory), and a memory inside it is not refreshed from a suspected sample. ``suspected``
holds the last call's flags for the detection metrics (:mod:`resform.evaluation.rollout`).

Array API (torch and NumPy alike); shapes as :class:`Measurements`, ``[B, F]`` per
follower.
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace

from resform.control.classical import neighbour_slot_error
from resform.simulation import memory
from resform.simulation.observation import Measurements, PolicyObservation, policy_observation

Array = Any

#: The innovation / residual (m) above which a linked follower is suspected. Chosen on the
#: validation set (docs/design.md, "Spoofing detection"), never on the evaluation cells.
SPOOF_THRESHOLD = 0.3
#: Seconds after its last jump at which a follower's bias estimate expires.
SPOOF_HORIZON = 10.0


def _norm(x: Array) -> Array:
    xp = array_namespace(x)
    return xp.sqrt(xp.sum(x * x, axis=-1))


def leader_residual(meas: Measurements) -> tuple[Array, Array]:
    """``||(leader_rel - p*_1i) - (nbr_offset - nbr_rel)_leader||`` ``[B, F]`` (0 where
    undefined) and where it is defined ``[B, F]`` bool: the link up and the leader
    among the sensed neighbours."""
    xp = array_namespace(meas.ego_vel)
    row = meas.nbr_mask & (meas.nbr_index == 0)  # [B, F, M]: at most one per follower
    w = xp.astype(row, meas.ego_vel.dtype)[..., None]
    view = xp.sum(w * (meas.nbr_offset - meas.nbr_rel), axis=-2)  # [B, F, 3]
    defined = meas.link_up & xp.any(row, axis=-1)
    res = _norm((meas.leader_rel - meas.offsets) - view)
    return xp.where(defined, res, xp.zeros_like(res)), defined


def as_jammed(meas: Measurements, where: Array) -> Measurements:
    """``meas`` with the leader link of the followers ``where`` (``[B, F]`` bool) down and
    its data blanked, exactly as a jammer leaves it."""
    xp = array_namespace(meas.ego_vel)
    keep = xp.astype(~where, meas.ego_vel.dtype)[..., None]
    return meas._replace(link_up=meas.link_up & ~where, leader_rel=meas.leader_rel * keep,
                         leader_vel=meas.leader_vel * keep, leader_acc=meas.leader_acc * keep)


class SpoofDetector:
    """The two tests of the module docstring, with the memory they need (per environment
    and follower; :meth:`reset` for a new batch of episodes)."""

    def __init__(self, dt: float, threshold: float = SPOOF_THRESHOLD,
                 horizon: float = SPOOF_HORIZON) -> None:
        if not threshold > 0:
            raise ValueError(f"spoof threshold must be > 0 m, got {threshold}")
        if not horizon > 0:
            raise ValueError(f"spoof horizon must be > 0 s, got {horizon}")
        self.dt, self.threshold, self.horizon = float(dt), float(threshold), float(horizon)
        self.reset()

    def reset(self) -> None:
        self.last: memory.LeaderMemory | None = None  # the last raw sample, carried
        self.previous: Array | None = None  # [B, F] the link was up the step before
        self.bias: Array | None = None  # [B, F, 3] the sum of the jumps seen
        self.since: Array | None = None  # [B, F] s since the last jump

    def __call__(self, meas: Measurements) -> Array:
        """``[B, F]`` bool: the followers whose link this step is suspected."""
        xp = array_namespace(meas.ego_vel)
        if self.last is None or self.last.rel.shape != meas.leader_rel.shape:
            self.last, self.previous = None, xp.zeros_like(meas.link_up)
            self.bias = xp.zeros_like(meas.leader_rel)
            self.since = xp.zeros(meas.link_up.shape, dtype=meas.ego_vel.dtype)
        carried = memory.update(self.last, as_jammed(meas, ~xp.zeros_like(meas.link_up)),
                                self.dt)
        jump = meas.leader_rel - carried.rel
        seen = meas.link_up & self.previous & carried.known & (_norm(jump) > self.threshold)
        e_nbr, has = neighbour_slot_error(meas)
        towards = has & (_norm(meas.leader_rel - meas.offsets - e_nbr)
                         < _norm(carried.rel - meas.offsets - e_nbr))
        self.bias = xp.where(seen[..., None],
                             xp.where(towards[..., None], xp.zeros_like(jump),
                                      self.bias + jump), self.bias)
        self.since = xp.where(seen, xp.zeros_like(self.since), self.since + self.dt)
        self.bias = xp.where((self.since > self.horizon)[..., None],
                             xp.zeros_like(self.bias), self.bias)
        res, sees_leader = leader_residual(meas)
        flag = ((meas.link_up & (_norm(self.bias) > self.threshold))
                | (sees_leader & (res > self.threshold)))
        self.last = memory.update(self.last, meas, self.dt)
        self.previous = meas.link_up
        return flag


class SpoofGuard:
    """``guard-<name>``: the controller ``inner`` behind :class:`SpoofDetector` (module
    docstring). Its observation is rebuilt from the guarded measurements, so the dual mode
    shows a suspected follower its neighbours, as under jamming."""

    def __init__(self, inner: Any, dt: float, threshold: float = SPOOF_THRESHOLD,
                 horizon: float = SPOOF_HORIZON) -> None:
        self.inner = inner
        self.detector = SpoofDetector(dt, threshold, horizon)
        self.suspected: Array | None = None

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()
        self.detector.reset()
        self.suspected = None

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None) -> Array:
        flag = self.suspected = self.detector(meas)
        guarded = as_jammed(meas, flag)
        return self.inner(guarded, policy_observation(guarded))
