"""Loading trained policies (shipped or a user's run) as controllers.

A policy directory holds ``policy.safetensors`` (weights + metadata: algo, encoder, n_max,
hidden) and, for shipped policies, ``meta.json`` (the command, seed, config and final
metrics that produced it). A training run directory works too: its ``final/`` policy, or
else its newest checkpoint.

A policy runs on any swarm: :class:`PolicyController` fits the scenario's neighbour buffer
to the one the policy was trained with (:func:`fit_neighbour_buffer`: the nearest rows
kept, masked zero rows added), as the flight runtime does (``resform.deployment.formation``).
"""

from __future__ import annotations

from pathlib import Path

import torch

from resform.learning.checkpoint import CheckpointError, load_policy_file
from resform.learning.encoders import FlattenEncoder
from resform.learning.locate import (  # noqa: F401 - re-exported
    SHIPPED,
    resolve_policy_file,
    shipped_dir,
    shipped_policy_names,
)
from resform.learning.networks import Actor, scenario_law_constants
from resform.simulation import memory as leader_memory
from resform.simulation.observation import OBS_NBR_DIM, Measurements, PolicyObservation
from resform.simulation.scenario import Scenario


def load_actor(name_or_dir: str | Path) -> tuple[Actor, dict[str, str]]:
    """The actor network (eval mode) and its metadata."""
    path = resolve_policy_file(name_or_dir)
    tensors, meta = load_policy_file(path)
    try:
        actor = Actor(meta["encoder"], int(meta["n_max"]), int(meta.get("hidden", 256)),
                      normalize=meta.get("normalize", "0") == "1",
                      fuse=meta.get("fuse", "concat"), memory=meta.get("memory", "0") == "1",
                      memory_fuse=meta.get("memory_fuse", "trunk"),
                      leader_acc=meta.get("leader_acc", "0") == "1",
                      residual=float(meta.get("residual", "0")),
                      residual_law=meta.get("residual_law", "displacement"),
                      residual_source=meta.get("residual_source", "estimate"),
                      correction=meta.get("correction", "always"),
                      correction_age=float(meta.get("correction_age", "1.0")))
        actor.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("actor.")})
    except (KeyError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"{path}: weights do not match a resform actor: {exc}") from exc
    bad = [k for k, v in actor.state_dict().items()
           if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:  # a diverged run's weights: every action would be NaN
        raise CheckpointError(f"{path}: non-finite values in the actor's {', '.join(bad[:3])}"
                              f"{' and more' if len(bad) > 3 else ''}")
    actor.eval()
    return actor, meta


def fit_neighbour_buffer(nbr_obs: torch.Tensor, nbr_mask: torch.Tensor,
                         n_max: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The neighbour buffer cut or padded to ``n_max`` rows.

    More rows than ``n_max``: the first ``n_max`` are kept. The buffer is sorted nearest
    first and front-filled (``resform.simulation.observation.select_nearest``), so these are
    the nearest neighbours, exactly the buffer a scenario with ``n_max`` rows gives.
    Fewer: zero rows with a False mask are appended, which is what the buffer holds where
    fewer neighbours are in range (padding rows are zero, ``docs/observation.md``), so a
    policy trained with ``n_max`` sees the input it saw in training for a smaller
    neighbourhood. Unchanged (the same tensors) when the sizes agree.

    Shapes:
        nbr_obs ``[..., M, D]``, nbr_mask ``[..., M]`` bool
        -> ``[..., n_max, D]``, ``[..., n_max]`` bool.
    """
    m = nbr_obs.shape[-2]
    if m == n_max:
        return nbr_obs, nbr_mask
    if m > n_max:
        return nbr_obs[..., :n_max, :], nbr_mask[..., :n_max]
    pad = n_max - m
    nbr = torch.cat([nbr_obs, nbr_obs.new_zeros(*nbr_obs.shape[:-2], pad, nbr_obs.shape[-1])],
                    dim=-2)
    mask = torch.cat([nbr_mask, nbr_mask.new_zeros(*nbr_mask.shape[:-1], pad)], dim=-1)
    return nbr, mask


def actor_n_max(actor: Actor) -> int | None:
    """The buffer size an actor's input is fixed to: the attention-free encoder's
    ``n_max``; ``None`` for the attention encoders, which take any size."""
    enc = actor.net.encoder
    if isinstance(enc, FlattenEncoder):  # out_dim = n_max * (D_nbr + 1): rows and mask
        return enc.out_dim // (OBS_NBR_DIM + 1)
    return None


class PolicyController:
    """Deterministic (mean) action of a trained actor; sees only the policy observation.

    The action is recomputed every ``decision_period`` calls and held in between, as in
    training. Call :meth:`reset` at the start of an episode.

    ``n_max``: the neighbour-buffer size the actor is fed (:func:`fit_neighbour_buffer`,
    the nearest kept, masked zero rows added), whatever the scenario's ``n_max``:
    :func:`load_policy_controller` passes the size the policy was trained with, as the
    flight runtime feeds it. ``None``: the attention-free encoder's fixed size, else the
    scenario's buffer as it is (the attention encoders take any size).

    An actor with leader memory (``actor.net.memory``) gets o1 with the memory's columns
    (:mod:`resform.simulation.memory`), which this controller carries per (environment,
    follower): updated at every call (one simulator step ``dt``; ``memory_source`` as the
    policy was trained, ``"relay"`` adding the neighbours' relayed estimates), emptied by
    :meth:`reset`, as the trainer does.

    ``law_refresh`` (``PPOConfig.law_refresh``, a residual actor): between decisions the
    held action's law part follows each call's observation
    (:meth:`~resform.learning.networks.Actor.law_on_observation`), as in training.

    With ``memory_source = "relay-sensed-law"`` it reports ``suspected`` ``[B, F]`` after
    each call, the spoofing flags of ``relay-sensed`` (:func:`leader_memory.contradicted`),
    for the detection metrics.

    ``law`` (a residual actor): its law's constants ``[4]``
    (:func:`~resform.learning.networks.law_constants`) in place of the saved ones;
    :func:`load_policy_controller` gives the scenario's own with ``law_per_scenario``.
    """

    def __init__(self, actor: Actor, name: str = "policy", decision_period: int = 1,
                 n_max: int | None = None, dt: float | None = None,
                 memory_source: str = "own", law_refresh: bool = False,
                 law: torch.Tensor | None = None) -> None:
        self.actor = actor
        self.name = name
        self.decision_period = max(1, int(decision_period))
        self.n_max = n_max if n_max is not None else actor_n_max(actor)
        self.uses_memory = bool(getattr(actor.net, "memory", False))
        if self.uses_memory and dt is None:
            raise ValueError("PolicyController: a policy with leader memory needs the "
                             "control step dt")
        self.dt = dt
        self.memory_source = memory_source
        self.law_refresh = bool(law_refresh)
        self.law = law
        if self.uses_memory and memory_source == "relay-sensed-law":
            # spoofing flags for the detection metrics, as relay-sensed reports them
            from resform.control.spoofing import SPOOF_THRESHOLD

            self.threshold = SPOOF_THRESHOLD
            self.suspected: torch.Tensor | None = None
        self.reset()

    def reset(self) -> None:
        self._calls = 0
        self._held: torch.Tensor | None = None
        self._law0: torch.Tensor | None = None
        self.memory: leader_memory.LeaderMemory | None = None
        if hasattr(self, "suspected"):
            self.suspected = None

    @torch.no_grad()
    def __call__(self, meas: Measurements, obs: PolicyObservation) -> torch.Tensor:
        """Shapes: ``obs`` self ``[B, F, 10]``, nbr ``[B, F, M, 6]``, mask ``[B, F, M]``
        (any M) -> action ``[B, F, 4]``."""
        self_obs = obs.self_obs
        if self.uses_memory:
            self.memory, self_obs = leader_memory.observe(
                self.memory, meas, self_obs, self.dt, self.memory_source,
                getattr(self.actor.net, "leader_acc", False))
            if hasattr(self, "suspected"):
                self.suspected = leader_memory.contradicted(self.memory, meas, self.threshold)
        if self._held is None or self._calls % self.decision_period == 0:
            nbr, mask = obs.nbr_obs, obs.nbr_mask
            if self.n_max is not None:
                nbr, mask = fit_neighbour_buffer(nbr, mask, self.n_max)
            self._held = self.actor(self_obs, nbr, mask, self.law)
            self._calls += 1
            if self.law_refresh:
                self._law0 = self.actor.law_on_observation(self_obs, self.law)
            return self._held
        self._calls += 1
        if self.law_refresh:
            assert self._law0 is not None
            return (self._held + self.actor.law_on_observation(self_obs, self.law) - self._law0
                    ).clamp(-1.0, 1.0)
        return self._held


def load_policy_controller(name: str, scenario: Scenario,
                           policy_dir: str | Path | None = None) -> PolicyController:
    """The policy ``name`` (or the one in ``policy_dir``) as a controller for ``scenario``,
    any swarm size: its neighbour buffer is fitted to the policy's training ``n_max``
    (:class:`PolicyController`). ``scenario`` is not needed for that (the buffer is fitted
    at every call); with ``law_per_scenario`` its drones' velocity-loop time constant and
    ``v_max`` are the residual law's."""
    actor, meta = load_actor(policy_dir if policy_dir is not None else name)
    own_law = meta.get("law_per_scenario", "0") == "1"
    law = scenario_law_constants(scenario) if own_law else None
    return PolicyController(actor, name, int(meta.get("decision_period", "1")),
                            n_max=int(meta["n_max"]), dt=scenario.dt,
                            memory_source=meta.get("memory_source", "own"),
                            law_refresh=meta.get("law_refresh", "0") == "1", law=law)
