"""Separation: a push away from sensed neighbours, added to any controller's command.

``sep-<name>`` (:mod:`resform.evaluation.controllers`) is controller ``name`` with it.
Each follower adds to its velocity command a push away from every drone in its neighbour
buffer (the leader included) closer than ``d_safe = 2 x collision_distance``::

    v_sep_i = K * sum_j max(0, d_safe - |r'_ij|) / d_safe * (-r'_ij / |r'_ij|)
    r'_ij   = r_ij + (v_j - v_i) * H * dt

The push is clipped to ``K = 2 m/s`` in norm (1 m/s at the collision distance itself), and
the command to ``v_max`` per axis. ``r'_ij`` is the neighbour predicted to when the push
acts, through the scenario's declared measurement and command delays (``H`` steps) at the
measured relative velocity: pushing from positions as old as the delay made collisions
(``docs/design.md``, "Separation through the delays"). Neighbour sensing is never jammed or
spoofed, so the term acts in every mode. Both constants are fixed, not fitted. A law that
remembers its commands (the predicting laws) remembers its own, without the push.

Measured (``scripts/separation.py``) on ``relay-reach``: on the 36 validation scenarios it
cuts the mean collision rate from 0.0336 to 0.0129 and the mean e_f from 0.2201 to 0.2188 m;
on the robustness matrix, the mean collision rate from 0.0106 to 0.0046, with no cell
brought under 0.005 that was not there. Simulation only: ``resform fly`` does not have it.

Shapes: B environments, F followers, M neighbour slots; torch tensors.
"""

from __future__ import annotations

from typing import Any

import torch

from resform.simulation.observation import Measurements, PolicyObservation
from resform.simulation.scenario import Scenario

#: m/s: the push at zero distance; half of it at the collision distance (d_safe / 2).
K_SEP = 2.0


def separation_velocity(nbr_rel: torch.Tensor, nbr_mask: torch.Tensor, d_safe: float,
                        gain: float = K_SEP) -> torch.Tensor:
    """``[B, F, 3]`` push (m/s) away from the sensed drones closer than ``d_safe``.

    Shapes: ``nbr_rel`` ``[B, F, M, 3]`` (p_j - p_i), ``nbr_mask`` ``[B, F, M]``."""
    dist = torch.linalg.vector_norm(nbr_rel, dim=-1, keepdim=True).clamp(min=1e-6)
    weight = ((d_safe - dist) / d_safe).clamp(min=0.0) * nbr_mask[..., None]
    push = -(weight * nbr_rel / dist).sum(dim=-2) * gain
    norm = torch.linalg.vector_norm(push, dim=-1, keepdim=True)
    return push * (gain / norm.clamp(min=gain))


class Separated:
    """``inner`` with :func:`separation_velocity` added to its velocity command. ``ahead``
    (the default, ``sep-<name>``) predicts the neighbours through the declared delays;
    ``ahead = False`` pushes from the positions as measured (kept to rerun the first
    measurement)."""

    def __init__(self, inner: Any, scenario: Scenario, ahead: bool = True) -> None:
        self.inner = inner
        self.d_safe = 2.0 * scenario.collision_distance
        self.v_max = scenario.dynamics.v_max
        steps = scenario.sensing.delay + scenario.actuation.delay if ahead else 0
        self.lead = steps * scenario.dt  # s from the measurement to the push acting

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()

    def __call__(self, meas: Measurements, obs: PolicyObservation | None = None
                 ) -> torch.Tensor:
        act = self.inner(meas, obs).clone()
        rel = meas.nbr_rel + (meas.nbr_vel - meas.ego_vel[..., None, :]) * self.lead
        push = separation_velocity(rel, meas.nbr_mask, self.d_safe)
        act[..., :3] = (act[..., :3] + push / self.v_max).clamp(-1.0, 1.0)
        return act
