"""Run a controller on a scenario for some episodes (batched) and compute the metrics.

Metric definitions (PAPER-NOTES section 6, ``docs/metrics.md``):

* formation error of follower i in an episode: ``e_f,i = (1/T_max) sum_{t=1..T_max}
  ||p_i(t) - p*_i(t)||`` with ``p*_i(t) = p_1(t) + p*_1i`` (the actual leader's position
  plus the slot offset); the reported ``formation_error`` is the mean over followers and
  episodes.
* one collision is one unordered pair of drones (leader included) closer than the
  collision distance at one step; ``collision_rate = collisions / T_max`` per episode,
  averaged over episodes.
* ``attacked_fraction``: the fraction of follower-steps whose leader link was jammed.
* ``spoof_detection`` (only for a controller that reports suspected followers, the
  ``guard-<name>`` of :mod:`resform.control.spoofing` and ``relay-sensed``):
  ``detection_rate``, the fraction
  of spoofed follower-steps (flag up, false leader data) it suspected, and
  ``false_alarm_rate``, the fraction of honestly linked follower-steps it suspected
  (``None`` where there is no such step); a step's flag is the one the controller acted
  on, paired with the link state it was measured in.

All controllers are evaluated on identical initial conditions for a given seed.

A metric that comes out NaN or infinite is never reported: :meth:`Rollout.summary` raises
:class:`MetricError` naming the scenario, the controller and the metric, so ``resform eval``,
``table`` and ``reproduce`` exit 2 before writing anything (the scenario loader rejects
every value known to cause one; this is the last guard).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tqdm import trange

from resform.simulation.core import Simulator
from resform.simulation.observation import Measurements, PolicyObservation
from resform.simulation.scenario import Scenario

Controller = Callable[[Measurements, PolicyObservation], torch.Tensor]


class MetricError(ValueError):
    """A metric is NaN or infinite; the message names the scenario, controller and metric."""


def _first_non_finite(value: Any, path: str = "") -> tuple[str, float] | None:
    """The first NaN or infinite number in a (nested) summary, with its key path."""
    if isinstance(value, dict):
        items: Any = ((f"{path}.{k}" if path else str(k), v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{path}[{k}]", v) for k, v in enumerate(value))
    else:
        bad = isinstance(value, float) and not math.isfinite(value)
        return (path, value) if bad else None
    for p, v in items:
        found = _first_non_finite(v, p)
        if found:
            return found
    return None


@dataclass
class Rollout:
    """Recorded episodes. Shapes (T steps, E episodes, F followers, N drones, A attackers):
    formation_error ``[T, E, F]``; collisions ``[T, E]``; attacked ``[T, E, F]`` bool;
    positions ``[T + 1, E, N, 3]`` (includes the spawn); attacker_pos ``[E, A, 3]``;
    reward ``[T, E, F]``; spoofed ``[T, E, F]`` bool (link up but carrying false leader
    data; ``None`` in rollouts recorded before it existed); suspected ``[T, E, F]`` bool
    (the controller's spoofing flags, on the measurements it acted on at each step;
    ``None`` for a controller that reports none)."""

    scenario: Scenario
    controller: str
    seed: int
    formation_error: np.ndarray
    collisions: np.ndarray
    attacked: np.ndarray
    positions: np.ndarray
    attacker_pos: np.ndarray
    reward: np.ndarray
    spoofed: np.ndarray | None = None
    suspected: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return self.scenario.dt

    def summary(self) -> dict:
        """The ``results.json`` content (see module docstring for the definitions).

        Raises:
            MetricError: a metric is NaN or infinite.
        """
        summ = self._summary()
        found = _first_non_finite(summ)
        if found:
            raise MetricError(
                f"controller '{self.controller}' on scenario '{self.scenario.name}': metric "
                f"{found[0]} is {found[1]}, not a finite number; nothing written")
        return summ

    def spoof_detection(self) -> dict | None:
        """``detection_rate`` / ``false_alarm_rate`` (module docstring), or ``None``."""
        if self.suspected is None or self.spoofed is None:
            return None
        # the flag at step t is raised on the measurements after step t - 1, whose link
        # state is step t - 1's record: pair them (step 0's flag has no record before it)
        sus, spoofed = self.suspected[1:], self.spoofed[:-1]
        honest = ~self.attacked[:-1] & ~spoofed
        rate = lambda pool: float(sus[pool].mean()) if pool.any() else None  # noqa: E731
        return {"detection_rate": rate(spoofed), "false_alarm_rate": rate(honest)}

    def _summary(self) -> dict:
        T = self.scenario.episode_steps
        ef_ep_f = self.formation_error.mean(axis=0)  # [E, F]
        cr_ep = self.collisions.sum(axis=0) / T  # [E]
        att_ep = self.attacked.mean(axis=(0, 2))  # [E]
        return {
            "controller": self.controller,
            "mission": self.scenario.name,
            "episodes": int(ef_ep_f.shape[0]),
            "seed": self.seed,
            "episode_steps": T,
            "dt": self.scenario.dt,
            "formation_error": float(ef_ep_f.mean()),
            "formation_error_std_over_episodes": float(ef_ep_f.mean(axis=1).std()),
            "collision_rate": float(cr_ep.mean()),
            "attacked_fraction": float(self.attacked.mean()),
            "return_mean": float(self.reward.sum(axis=0).mean()),
            **({} if self.suspected is None else {"spoof_detection": self.spoof_detection()}),
            "per_episode": [
                {
                    "formation_error": float(ef_ep_f[e].mean()),
                    "collision_rate": float(cr_ep[e]),
                    "collisions": int(self.collisions[:, e].sum()),
                    "attacked_fraction": float(att_ep[e]),
                    "formation_error_per_follower": [float(x) for x in ef_ep_f[e]],
                }
                for e in range(ef_ep_f.shape[0])
            ],
            "per_follower": {
                "formation_error": [float(x) for x in ef_ep_f.mean(axis=0)],
                "attacked_fraction": [float(x) for x in self.attacked.mean(axis=(0, 1))],
            },
        }


@torch.inference_mode()
def run_episodes(scenario: Scenario, controller: Controller, name: str, episodes: int = 10,
                 seed: int = 0, progress: bool = False) -> Rollout:
    """Roll ``episodes`` episodes of ``scenario`` at once (one batch) under ``controller``."""
    sim = Simulator(scenario, seed=seed)
    out = sim.reset(episodes)
    if hasattr(controller, "reset"):
        controller.reset()
    T = scenario.episode_steps
    E, F, N = episodes, scenario.n_followers, scenario.n_agents
    ef = np.zeros((T, E, F), np.float32)
    col = np.zeros((T, E), np.int64)
    att = np.zeros((T, E, F), bool)
    rew = np.zeros((T, E, F), np.float32)
    spf = np.zeros((T, E, F), bool)
    sus = np.zeros((T, E, F), bool)
    reports = hasattr(controller, "suspected")
    pos = np.zeros((T + 1, E, N, 3), np.float32)
    pos[0] = out.state.pos.numpy()
    for t in trange(T, desc=f"{name} on {scenario.name}", disable=not progress, unit="step",
                    leave=False):
        action = controller(out.meas, out.obs)
        if reports:
            sus[t] = np.asarray(controller.suspected)
        out = sim.step(out.state, action)
        m = out.metrics
        ef[t] = m["formation_error"].numpy()
        col[t] = m["collisions"].numpy()
        att[t] = m["attacked"].numpy()
        rew[t] = out.reward.numpy()
        spf[t] = m["spoofed"].numpy()
        pos[t + 1] = out.state.pos.numpy()
    return Rollout(scenario, name, seed, ef, col, att, pos, out.state.attacker_pos.numpy(), rew,
                   spf, sus if reports else None)
