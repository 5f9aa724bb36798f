"""Loading trained policies (shipped or a user's run) as controllers.

A policy directory holds ``policy.safetensors`` (weights + metadata: algo, encoder, n_max,
hidden) and, for shipped policies, ``meta.json`` (the command, seed, config and final
metrics that produced it). A training run directory works too: its ``final/`` policy, or
else its newest checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import torch

from resform.learning.checkpoint import CheckpointError, load_policy_file
from resform.learning.locate import (  # noqa: F401 - re-exported
    SHIPPED,
    resolve_policy_file,
    shipped_dir,
    shipped_policy_names,
)
from resform.learning.networks import Actor
from resform.simulation.observation import Measurements, PolicyObservation
from resform.simulation.scenario import Scenario


def load_actor(name_or_dir: str | Path) -> tuple[Actor, dict[str, str]]:
    """The actor network (eval mode) and its metadata."""
    path = resolve_policy_file(name_or_dir)
    tensors, meta = load_policy_file(path)
    try:
        actor = Actor(meta["encoder"], int(meta["n_max"]), int(meta.get("hidden", 256)),
                      normalize=meta.get("normalize", "0") == "1",
                      fuse=meta.get("fuse", "concat"))
        actor.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("actor.")})
    except (KeyError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"{path}: weights do not match a resform actor: {exc}") from exc
    actor.eval()
    return actor, meta


class PolicyController:
    """Deterministic (mean) action of a trained actor; sees only the policy observation.

    The action is recomputed every ``decision_period`` calls and held in between, as in
    training. Call :meth:`reset` at the start of an episode.
    """

    def __init__(self, actor: Actor, name: str = "policy", decision_period: int = 1) -> None:
        self.actor = actor
        self.name = name
        self.decision_period = max(1, int(decision_period))
        self._calls = 0
        self._held: torch.Tensor | None = None

    def reset(self) -> None:
        self._calls = 0
        self._held = None

    @torch.no_grad()
    def __call__(self, meas: Measurements, obs: PolicyObservation) -> torch.Tensor:
        if self._held is None or self._calls % self.decision_period == 0:
            self._held = self.actor(obs.self_obs, obs.nbr_obs, obs.nbr_mask)
        self._calls += 1
        return self._held


def load_policy_controller(name: str, scenario: Scenario,
                           policy_dir: str | Path | None = None) -> PolicyController:
    actor, meta = load_actor(policy_dir if policy_dir is not None else name)
    n_max = int(meta["n_max"])
    if meta["encoder"] in ("flatten", "mlp") and n_max != scenario.n_max:
        raise CheckpointError(
            f"policy '{name}' (attention-free) was trained with n_max = {n_max}; the scenario "
            f"'{scenario.name}' has n_max = {scenario.n_max}")
    return PolicyController(actor, name, int(meta.get("decision_period", "1")))
