"""A TorchRL ``EnvBase`` over the batched simulator core (optional extra ``resform[torchrl]``).

Lets TorchRL's learners (``SyncDataCollector``, ``MultiAgentMLP``, ``ClipPPOLoss``, ``GAE``,
...) drive the same dynamics, sensing, DoS rule, dual-mode observation and reward as our
trainers: every call goes through :func:`resform.simulation.core.reset`,
:func:`~resform.simulation.core.reset_where` and the step of
:func:`~resform.simulation.core.make_step_fn`. The env is a thin, exact view of the core:
no Python loop over environments or agents, B environments x F followers are tensor axes.

Nothing else in ``resform`` imports this module (or TorchRL): import it only where TorchRL
is installed (``pip install 'resform[torchrl]'``).

One env step is one *decision*: the action is held for ``decision_period`` simulator steps
(ML-Agents' DecisionRequester, as our trainers do) and the rewards of those steps add up,
so a collected frame of B envs is B x F agent-steps, the unit our step budgets count.

Keys and shapes (B = ``num_envs``, F followers, M = ``n_max``; one agent group
``"followers"``, the scripted leader is not an agent):

* observation: ``("followers", "self_obs")`` ``[B, F, 10]`` float (o1),
  ``("followers", "nbr_obs")`` ``[B, F, M, 6]`` float (the padded neighbour buffer o2),
  ``("followers", "nbr_mask")`` ``[B, F, M]`` bool (layout: :mod:`resform.simulation.observation`);
  and, for logging only (no policy input), ``("followers", "formation_error")`` ``[B, F, 1]``
  (m, the mean over the decision's simulator steps of the true slot error);
* action: ``("followers", "action")`` ``[B, F, 4]`` bounded [-1, 1] (the normalised velocity
  command and yaw rate; values outside are clipped by the simulator, ML-Agents style);
* reward: ``("followers", "reward")`` ``[B, F, 1]``, the paper's per-follower reward summed
  over the decision's simulator steps;
* ``done``, ``truncated``, ``terminated`` ``[B, 1]`` bool at the root: episodes end only by
  their time limit, so ``truncated == done`` and ``terminated`` is always False (bootstrap
  the value there; a learner with per-agent done keys expands these to ``[B, F, 1]``).

Resets: :meth:`reset` without a ``"_reset"`` entry re-spawns every env; with a ``"_reset"``
mask ``[B, 1]`` (what TorchRL's collectors pass after a partial ``done``) only those envs
are re-spawned (:func:`~resform.simulation.core.reset_where`), the others keep their state.
Randomness comes from one CPU generator, seeded by ``seed`` and by :meth:`set_seed`; the
same seed gives the same episodes as ``core.reset(params, B, torch.Generator().manual_seed(seed))``.

``stagger`` (ours, as ``PPOConfig.stagger``): after a full reset each env's first episode
ends at a random decision (a truncation like any), so that the envs spread over the
episode's phases; later episodes have the scenario's length. Off by default (the exact view).

Example::

    from torchrl.envs.utils import check_env_specs
    env = make_env("circle", num_envs=4)
    check_env_specs(env)
    td = env.rollout(10)          # td["next", "followers", "reward"]: [4, 10, F, 1]
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from resform.simulation import core
from resform.simulation.observation import OBS_NBR_DIM, OBS_SELF_DIM
from resform.simulation.scenario import Scenario, load_scenario

__all__ = ["FormationTorchRLEnv", "make_env", "GROUP"]

#: The one agent group's name.
GROUP = "followers"


def _pick(keep: torch.Tensor, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """``old`` where ``keep`` ``[B]`` is True, else ``new`` (batch-first tensors)."""
    return torch.where(keep.reshape(-1, *([1] * (old.dim() - 1))), old, new)


def _where(keep: torch.Tensor, old: NamedTuple, new: NamedTuple,
           skip: tuple[str, ...] = ()) -> NamedTuple:
    """:func:`_pick` field by field (``skip``: unbatched fields, taken from ``old``)."""
    return type(old)(**{f: getattr(old, f) if f in skip else
                        _pick(keep, getattr(old, f), getattr(new, f)) for f in old._fields})


class FormationTorchRLEnv(EnvBase):
    """TorchRL environment of ``num_envs`` formations (see the module docstring)."""

    batch_locked = True

    def __init__(self, scenario: Scenario | str, num_envs: int, device: str | torch.device = "cpu",
                 decision_period: int = 5, seed: int = 0, compiled: bool | str = False,
                 stagger: bool = False) -> None:
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if int(decision_period) < 1:
            raise ValueError(f"decision_period must be >= 1, got {decision_period}")
        super().__init__(device=device, batch_size=torch.Size([int(num_envs)]))
        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.params = core.SimParams.from_scenario(self.scenario, self.device)
        self.decision_period = int(decision_period)
        self.stagger = bool(stagger)
        self._step_fn = make = core.make_step_fn(self.params, compiled)
        self.step_mode = make.mode
        self._gen = torch.Generator().manual_seed(int(seed))
        self._out: core.StepOutput | None = None
        self._limit: torch.Tensor | None = None  # [B] simulator step at which each episode ends
        self._make_specs()

    # ------------------------------------------------------------------ specs

    def _make_specs(self) -> None:
        B, F, M = self.batch_size[0], self.scenario.n_followers, self.scenario.n_max
        dev = self.device
        self.observation_spec = Composite({GROUP: Composite({
            "self_obs": Unbounded((B, F, OBS_SELF_DIM), device=dev),
            "nbr_obs": Unbounded((B, F, M, OBS_NBR_DIM), device=dev),
            "nbr_mask": Categorical(2, (B, F, M), dtype=torch.bool, device=dev),
            "formation_error": Unbounded((B, F, 1), device=dev),
        }, shape=(B, F), device=dev)}, shape=(B,), device=dev)
        self.action_spec = Composite({GROUP: Composite({
            "action": Bounded(-1.0, 1.0, (B, F, core.ACTION_DIM), device=dev),
        }, shape=(B, F), device=dev)}, shape=(B,), device=dev)
        self.reward_spec = Composite({GROUP: Composite({
            "reward": Unbounded((B, F, 1), device=dev),
        }, shape=(B, F), device=dev)}, shape=(B,), device=dev)
        flag = Categorical(2, (B, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(),
                                   truncated=flag.clone(), shape=(B,), device=dev)

    @property
    def n_followers(self) -> int:
        return self.scenario.n_followers

    @property
    def sim_output(self) -> core.StepOutput | None:
        """The core's latest :class:`~resform.simulation.core.StepOutput` (state, measurements)."""
        return self._out

    # ------------------------------------------------------------------ API

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._gen = torch.Generator().manual_seed(int(seed))

    def _obs_td(self, out: core.StepOutput, error: torch.Tensor, done: torch.Tensor
                ) -> TensorDictBase:
        B, F = self.batch_size[0], self.n_followers
        group = TensorDict({
            "self_obs": out.obs.self_obs,
            "nbr_obs": out.obs.nbr_obs,
            "nbr_mask": out.obs.nbr_mask,
            "formation_error": error.unsqueeze(-1),
        }, batch_size=(B, F), device=self.device)
        d = done.reshape(B, 1)
        return TensorDict({GROUP: group, "done": d, "truncated": d.clone(),
                           "terminated": torch.zeros_like(d)}, batch_size=(B,),
                          device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size[0]
        T = self.scenario.episode_steps
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(B).to(torch.bool)
        if self._out is None or mask is None or bool(mask.all()):
            self._out = core.reset(self.params, B, self._gen)
            self._limit = torch.full((B,), T, dtype=torch.long, device=self.device)
            if self.stagger:
                dp = self.decision_period
                decisions = torch.randint(1, -(-T // dp) + 1, (B,), generator=self._gen)
                self._limit = torch.clamp(decisions * dp, max=T).to(self.device)
        else:
            self._out = core.reset_where(self.params, self._out, mask, self._gen)
            self._limit = torch.where(mask, torch.full_like(self._limit, T), self._limit)
        out = self._out
        return self._obs_td(out, out.metrics["formation_error"],
                            torch.zeros(B, dtype=torch.bool, device=self.device))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._out is None:
            raise RuntimeError("FormationTorchRLEnv: call reset() before step()")
        action = tensordict.get((GROUP, "action"))
        dp = self.decision_period
        out = self._out
        reward = torch.zeros_like(out.reward)
        error = torch.zeros_like(out.metrics["formation_error"])
        done = torch.zeros_like(out.done)
        for _ in range(dp):
            new = self._step_fn(self.params, out.state, action)
            live = (~done).to(reward.dtype).unsqueeze(-1)  # [B, 1]: envs still in the decision
            reward = reward + new.reward * live
            error = error + new.metrics["formation_error"] * live
            ended = new.done | (new.state.step >= self._limit)
            if bool(done.any()):
                # envs whose episode ended earlier in this decision keep their final output
                new = core.StepOutput(
                    _where(done, out.state, new.state),
                    _where(done, out.meas, new.meas, skip=("offsets",)),
                    _where(done, out.obs, new.obs), new.reward, new.done,
                    {n: _pick(done, out.metrics[n], v) for n, v in new.metrics.items()})
            out = new
            done = done | ended
        n_steps = out.state.step - self._out.state.step  # [B] simulator steps taken
        self._out = out
        error = error / n_steps.clamp_min(1).to(error.dtype).unsqueeze(-1)
        td = self._obs_td(out, error, done)
        td.set((GROUP, "reward"), reward.unsqueeze(-1))
        return td


def make_env(scenario: Scenario | str, num_envs: int, device: str | torch.device = "cpu",
             decision_period: int = 5, seed: int = 0, compiled: bool | str = False,
             stagger: bool = False) -> FormationTorchRLEnv:
    """A :class:`FormationTorchRLEnv` of ``num_envs`` envs of ``scenario`` (a
    :class:`Scenario`, a built-in name or a TOML path) on ``device``.

    ``compiled``: the simulator step of :func:`~resform.simulation.core.make_step_fn`
    (``False``: the eager step, equal to :func:`~resform.simulation.core.step`; ``True`` /
    ``"compiled"`` / ``"auto"``: ``torch.compile``-d, same outputs to float32 rounding).
    ``seed`` seeds the spawn generator; ``stagger``: see the module docstring."""
    return FormationTorchRLEnv(scenario, num_envs, device, decision_period, seed, compiled,
                               stagger)
