"""Separation: a push away from sensed neighbours, added to any controller's command.

``sep-<name>`` (:mod:`resform.evaluation.controllers`) is controller ``name`` with it.
Each follower adds to its velocity command a push away from every drone in its neighbour
buffer (the leader included) closer than ``d_safe = 2 x collision_distance``::

    v_sep_i = K * sum_j max(0, d_safe - |r'_ij|) / d_safe * (-r'_ij / |r'_ij|)
    r'_ij   = r0 + (v_j - v_i) t*,   r0 = r_ij + (v_j - v_i) * H * dt,
    t*      = clip(-(r0 . (v_j - v_i)) / |v_j - v_i|^2, 0, T)

The push is clipped to ``K = 2 m/s`` in norm (1 m/s at the collision distance itself), and
the command to ``v_max`` per axis. ``r'_ij`` is the neighbour predicted to when the push
acts, through the scenario's declared measurement and command delays (``H`` steps) at the
measured relative velocity: pushing from positions as old as the delay made collisions
(``docs/design.md``, "Separation through the delays"), and then to its closest approach
within the next ``T = 0.3 s`` (three time constants of the point mass's velocity loop): a
push from where the neighbour is let a fast crossing through (``docs/design.md``, "A push
that looks ahead"). Neighbour sensing is never jammed or spoofed, so the term acts in every
mode. The three constants are fixed, not fitted. A law that remembers its commands (the
predicting laws) remembers its own, without the push.

Measured (``scripts/separation.py --ahead --horizon 0.3``) on ``relay-reach``: on the 36
validation scenarios it cuts the mean collision rate from 0.0336 to 0.0033 and the mean e_f
from 0.2201 to 0.2150 m; on the robustness matrix, the mean collision rate from 0.0106 to
0.0011 (cr <= 0.005 in 90 cells of 93, against 85), at +1.6 mm of mean e_f, most of it in
the rate-limit and the 1 s replay cells (+0.4 mm once the relay laws' gains were slowed to
a declared rate limit, ``resform.control.classical.law_time_constant``).

Written in the array API, as :mod:`resform.control.laws` is: the simulator runs it on torch
(:class:`Separated`), the flight runtime on NumPy (``policy.source = "sep-<name>"``,
:class:`resform.deployment.formation.FormationController`, with ``control.law_latency`` as
the lead and ``d_safe`` twice the simulator's default collision distance).

Shapes: B environments (1 in flight), F followers, M neighbour slots.
"""

from __future__ import annotations

from typing import Any

from array_api_compat import array_namespace

from resform.simulation.observation import Measurements, PolicyObservation
from resform.simulation.scenario import Scenario

#: ``SEP + name``: controller (or flown policy) ``name`` with the push.
SEP = "sep-"

#: s: the push acts on each neighbour's closest approach within this time
HORIZON = 0.3

#: m/s: the push at zero distance; half of it at the collision distance (d_safe / 2).
K_SEP = 2.0


def separation_velocity(nbr_rel: Any, nbr_mask: Any, d_safe: float,
                        gain: float = K_SEP, now: Any = None) -> Any:
    """``[B, F, 3]`` push (m/s) away from the sensed drones closer than ``d_safe``.

    ``now``: where each neighbour is when the push acts, for a ``nbr_rel`` that is a
    predicted closest approach; where that approach is a contact (a head-on course: under
    the 1 um floor below which the direction is lost to rounding, and the push would be
    zero) the push is along ``now`` instead.

    Shapes: ``nbr_rel`` ``[B, F, M, 3]`` (p_j - p_i), ``nbr_mask`` ``[B, F, M]`` bool,
    ``now`` as ``nbr_rel``."""
    xp = array_namespace(nbr_rel)  # maximum/minimum: 10x cheaper than clip on NumPy
    dist = xp.maximum(xp.linalg.vector_norm(nbr_rel, axis=-1, keepdims=True), 1e-6)
    unit = nbr_rel / dist
    if now is not None:
        now_dist = xp.maximum(xp.linalg.vector_norm(now, axis=-1, keepdims=True), 1e-6)
        unit = xp.where(dist > 1e-6, unit, now / now_dist)
    weight = xp.maximum((d_safe - dist) / d_safe, 0.0) \
        * xp.astype(nbr_mask, nbr_rel.dtype)[..., None]
    push = -xp.sum(weight * unit, axis=-2) * gain
    norm = xp.linalg.vector_norm(push, axis=-1, keepdims=True)
    return push * (gain / xp.maximum(norm, gain))


def predicted_neighbours(meas: Measurements, lead: float, horizon: float = 0.0) -> Any:
    """``[B, F, M, 3]`` each sensed neighbour's relative position ``lead`` s ahead, at the
    measured relative velocity: ``r0 = r_ij + (v_j - v_i) lead``; with ``horizon > 0`` its
    closest approach within the ``horizon`` s after that, ``r0 + (v_j - v_i) t*``,
    ``t* = clip(-(r0 . v_rel) / |v_rel|^2, 0, horizon)``."""
    v_rel = meas.nbr_vel - meas.ego_vel[..., None, :]
    r0 = meas.nbr_rel + v_rel * lead
    if horizon <= 0.0:
        return r0
    xp = array_namespace(r0)
    speed2 = xp.maximum(xp.sum(v_rel * v_rel, axis=-1, keepdims=True), 1e-12)
    t_star = xp.minimum(xp.maximum(-xp.sum(r0 * v_rel, axis=-1, keepdims=True) / speed2,
                                   0.0), horizon)
    return r0 + v_rel * t_star


def separated_command(cmd: Any, meas: Measurements, d_safe: float, lead: float,
                      v_max: Any, horizon: float = 0.0) -> Any:
    """``[B, F, 3]`` velocity command ``cmd`` (m/s) plus the push from the neighbours
    predicted ``lead`` s ahead (:func:`predicted_neighbours`), clipped to ``v_max`` (m/s, a
    number or one per axis)."""
    xp = array_namespace(cmd)
    now = predicted_neighbours(meas, lead)
    closest = predicted_neighbours(meas, lead, horizon) if horizon > 0.0 else now
    push = separation_velocity(closest, meas.nbr_mask, d_safe, now=now)
    v = xp.asarray(v_max, dtype=cmd.dtype)
    return xp.minimum(xp.maximum(cmd + xp.astype(push, cmd.dtype), -v), v)


class Separated:
    """``inner`` with :func:`separation_velocity` added to its velocity command. ``ahead``
    (the default, ``sep-<name>``) predicts the neighbours through the declared delays;
    ``ahead = False`` pushes from the positions as measured (kept to rerun the first
    measurement). ``horizon`` (s): push from each neighbour's closest approach within that
    time (:func:`predicted_neighbours`; ``HORIZON`` by default; 0 is the neighbour when
    the push acts, the push before the horizon was added)."""

    def __init__(self, inner: Any, scenario: Scenario, ahead: bool = True,
                 horizon: float = HORIZON) -> None:
        self.inner = inner
        self.horizon = float(horizon)
        self.d_safe = 2.0 * scenario.collision_distance
        self.v_max = scenario.dynamics.v_max
        steps = scenario.sensing.delay + scenario.actuation.delay if ahead else 0
        self.lead = steps * scenario.dt  # s from the measurement to the push acting

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None) -> Any:
        """``[B, F, 4]`` the inner action with the push on its velocity part (in units of
        ``v_max``, clipped to [-1, 1])."""
        act = self.inner(meas, obs)
        xp = array_namespace(act)
        vel = separated_command(act[..., :3] * self.v_max, meas, self.d_safe, self.lead,
                                self.v_max, self.horizon) / self.v_max
        return xp.concat([vel, act[..., 3:]], axis=-1)
