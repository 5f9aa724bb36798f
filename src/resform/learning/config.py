"""Typed, checked training configurations; every field carries its help string.

The defaults are the paper's Table I (ML-Agents PPO / SAC) where it gives a value, and the
ML-Agents behaviour of PAPER-NOTES section 5 otherwise. Deviations are marked "(ours)".

The configs are pydantic models in strict mode (``docs/design.md`` says why pydantic):
building one checks every field before any work starts. Unknown fields, a value outside a
fixed set (``Literal``), a bool where a number is asked for (or a number for a bool), a
non-finite float and a value out of range are a :class:`ConfigError` naming the field,
the value and what is allowed; the CLI turns it into exit 2.

``algo`` is recorded in every ``config.json``, so a run directory says which trainer
resumes it (:func:`config_from_dict`, the one reader of saved configs, through
``resform.learning.runs.load_run_config``).
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from resform.learning.encoders import ENCODER_ALIASES, ENCODERS
from resform.learning.networks import FUSE_MODES

#: The commit before the lean core (issue 10): the options and values docs/design.md
#: measured and refuted were removed after it, and still run there.
PRE_LEAN_COMMIT = "e32411e"

#: Neighbour encoders (``resform.learning.encoders.make_encoder``) and how the encoder
#: meets o1 (``resform.learning.networks.EncodedMLP``): the one list of each.
Encoder = Literal[ENCODERS]  # type: ignore[valid-type]
Fuse = Literal[FUSE_MODES]  # type: ignore[valid-type]
Sim = Literal["auto", "compiled", "eager"]

_SCENARIO_HELP = ("training scenario: built-in name (train-tilt30, the shipped policies'; "
                  "train-tilt, 15 deg copies; train, the paper's planar pool) or TOML file")
_SIM_HELP = ("the rollout's simulator step: compiled (torch.compile, fast) | eager (the "
             "reference) | auto (compiled, eager with a warning where compiling fails)")


class ConfigError(ValueError):
    """A training config that cannot be built; the message names the field."""


def _f(default: Any, help: str, **constraints: Any) -> Any:  # noqa: A002 - mirrors argparse
    return Field(default, description=help, **constraints)


class _Config(BaseModel):
    """The fields PPO and SAC share, and the checking rules of both."""

    model_config = ConfigDict(extra="forbid", strict=True, validate_assignment=True,
                              allow_inf_nan=False)

    scenario: str = _f("train-tilt30", _SCENARIO_HELP, min_length=1)
    total_steps: int = _f(3_000_000, "agent-steps (follower decisions) to train for",
                          ge=0, le=10**12)
    seed: int = _f(0, "seed of the network init, the simulator and the action sampling",
                   ge=0, le=2**32 - 1)
    sim: Sim = _f("auto", _SIM_HELP)
    decision_period: int = _f(5, "simulator steps each action is held (ML-Agents' "
                              "DecisionRequester default 5: 10 Hz decisions at dt = 0.02)",
                              ge=1, le=1000)
    hidden: int = _f(256, "units in each of the two hidden layers", ge=1, le=65_536)
    checkpoints: int = _f(10, "checkpoints written over the run (plus the final one)",
                          ge=1, le=100_000)
    threads: int = _f(0, "torch intra-op threads; 0 keeps torch's default", ge=0, le=1024)

    @field_validator("encoder", mode="before", check_fields=False)
    @classmethod
    def _encoder_alias(cls, v: Any) -> Any:
        return ENCODER_ALIASES.get(v, v) if isinstance(v, str) else v

    def replace(self, **changes: Any) -> Any:
        """A checked copy with ``changes`` applied."""
        return config_from_dict(type(self), {**self.model_dump(), **changes})


class PPOConfig(_Config):
    """PPO on the batched simulator, one policy shared by every follower."""

    algo: Literal["ppo"] = _f("ppo", "the trainer (recorded so a run resumes with it)")
    encoder: Encoder = _f("gat", "neighbour encoder: gat | gat-sigmoid (the paper's plain "
                          "sigmoid) | entity | flatten (attention-free; alias mlp)")
    n_envs: int = _f(16, "parallel environments (each with F followers) (ours); "
                     "n_envs x F x horizon agent-steps make one update's buffer",
                     ge=1, le=65_536)
    horizon: int = _f(128, "time horizon: decisions per env per rollout; the trace is cut "
                      "and bootstrapped with V(next) there (the paper's Table I)",
                      ge=1, le=100_000)
    stagger: bool = _f(False, "spread the environments over the episode's phases: each "
                       "env's first episode ends at a random decision (ours; for more envs "
                       "with a shorter horizon, docs/design.md; off: all envs run in step)")
    batch_size: int = _f(1024, "minibatch size (agent-steps)", ge=1, le=10**7)
    epochs: int = _f(3, "passes over each rollout buffer", ge=1, le=1000)
    lr: float = _f(3e-4, "Adam learning rate (decays linearly to 1e-10)", ge=0.0, le=1.0)
    lr_schedule: Literal["linear", "constant"] = _f(
        "linear", "linear | constant (applies to lr, clip and entropy)")
    gamma: float = _f(0.99, "discount factor", ge=0.0, le=1.0)
    gae_lambda: float = _f(0.95, "GAE lambda", ge=0.0, le=1.0)
    clip_eps: float = _f(0.2, "PPO clip epsilon, also the value-clip range (decays to 0.1)",
                         gt=0.0, le=10.0)
    entropy_beta: float = _f(0.01, "entropy bonus (decays to 1e-5)", ge=0.0, le=100.0)
    value_coef: float = _f(0.5, "weight of the value loss", ge=0.0, le=1e6)
    max_grad_norm: float = _f(0.5, "global gradient-norm clip; 0 disables (ours)",
                              ge=0.0, le=1e6)
    normalize: bool = _f(True, "running observation normalisation (ML-Agents' normalize "
                         "option; on, see docs/design.md)")
    init_log_std: float = _f(math.log(1.0 / 3.0), "initial log-std of the Gaussian policy "
                             "(ML-Agents' std 1 on its [-3, 3] action scale)",
                             ge=-20.0, le=5.0)
    std_final: float = _f(0.0, "exploration schedule (ours): when > 0 the policy's std is "
                          "capped by a bound falling linearly from exp(init_log_std) at the "
                          "start to std_final at the end of training (the learned log-std "
                          "moves freely below it; in practice the cap binds throughout, "
                          "which makes the entropy bonus inert); 0: ML-Agents' learned std",
                          ge=0.0)
    fuse: Fuse = _f(
        "concat", "how the encoder output meets o1: concat (the paper's MLP(o1 || s')) | "
        "estimate (the encoder's link readout estimates the blanked link fields, the trunk "
        "acts on o1 alone, a jammed follower on its estimate as if linked; ours)")
    aux_coef: float = _f(0.0, "weight of the link estimator's auxiliary loss (needs fuse = "
                         "estimate): the link readout regresses the true slot error and "
                         "leader velocity from the neighbours, on every follower's data as "
                         "if jammed; 0 disables (ours)", ge=0.0, le=1e6)
    memory: bool = _f(False, "leader memory (ours, issue 14): o1 gains the constant-turn-rate "
                      "dead-reckoning of the last leader-link sample and its age (7 columns, "
                      "resform.simulation.memory), so a follower jammed with no neighbour "
                      "still has an estimate of the leader")
    memory_source: Literal["own", "relay", "relay-law", "relay-sensed-law"] = _f(
        "own", "what the leader memory holds (with memory = true): own (the follower's last "
        "link sample, dead-reckoned) | relay (ours, issue 14's multi-hop): the freshest of "
        "that and the estimates its sensed neighbours send over the inter-follower messages, "
        "3 hops per step (resform.simulation.memory.relay, as relay-displacement) | "
        "relay-law: relay, with the columns exactly what relay-reference's law flies on "
        "(the relayed leader acceleration with its tangential part; a follower with no "
        "sample yet, the blanked link's slot error -p*_1i) | relay-sensed-law: relay-law "
        "with the relay trusting a range-sensed leader over the link, and o1's link fields "
        "that trusted estimate (as relay-sensed: a spoofed link's position and velocity "
        "reach no input; its acceleration, which range sensing does not measure, does)")
    memory_fuse: Literal["trunk", "gate"] = _f(
        "trunk", "how the leader memory enters the actor (with memory = true): trunk (the "
        "trunk and the link readout both see its 7 columns) | gate (needs fuse = estimate; "
        "ours, issue 14): the trunk sees o1's ten columns as without memory, and a jammed "
        "follower's link estimate is a learned per-field blend g m + (1 - g) F agg of the "
        "remembered fields and the neighbour readout, the memory alone where it senses no "
        "neighbour")
    leader_acc: bool = _f(False, "leader acceleration (ours, issue 14; needs memory = true): "
                          "o1 gains 3 columns after the memory's, the leader acceleration the "
                          "follower knows (the link's; jammed, the remembered or relayed "
                          "turn's; resform.simulation.memory.acceleration), which the trunk "
                          "sees and the residual law takes as its feed-forward")
    residual: float = _f(0.0, "residual actor (ours, issue 14): the action is the "
                         "displacement law's command on o1 (on o1* with fuse = estimate: "
                         "the link readout's estimate where jammed) plus a learned "
                         "correction bounded by this many units of the normalised action "
                         "(1 = v_max); 0: the network's action alone (the paper's)",
                         ge=0.0, le=2.0)
    residual_law: Literal["displacement", "reference"] = _f(
        "displacement", "the law under the residual actor's correction (with residual > 0): "
        "displacement (the paper's, v_i + tau a, the classical controllers' command) | "
        "reference (ours, issue 14: v_1 + tau a_1 - e_i / (4 tau), critically damped, an "
        "absolute velocity command that exploration noise does not random-walk; "
        "resform.learning.networks.reference_action)")
    residual_source: Literal["estimate", "memory"] = _f(
        "estimate", "where the residual actor's law reads a jammed follower's leader data "
        "(with residual > 0): estimate (the link fields the trunk acts on: with fuse = "
        "estimate, the link readout's) | memory (ours, issue 14; needs memory = true: the "
        "remembered or relayed fields, relay-reference's; the network then only corrects)")
    correction: Literal["always", "jammed", "stale"] = _f(
        "always", "which followers the residual actor's learned correction acts on (with "
        "residual > 0): always | jammed (ours, issue 14): only a follower whose link flag "
        "is down; a linked one flies the law alone, exactly as precise as it | stale (ours, "
        "issue 14; needs memory = true): as jammed, and scaled by the staleness of the leader "
        "estimate the law flies on, from 0 at a fresh one (a link sample lost a step ago, a "
        "relayed or range-sensed estimate) to 1 at correction_age seconds or no sample yet")
    correction_age: float = _f(
        1.0, "with correction = stale: the memory age (s) at which the correction's gate "
        "reaches 1; it rises as the age feature age / (age + 5 s) does, from 0 at age 0",
        gt=0.0)
    law_refresh: bool = _f(False, "residual actors (ours, issue 14): between two decisions "
                           "the law part of the held action follows the measurements at "
                           "every simulator step; the executed action is the held one plus "
                           "the law's change since the decision (Actor.law_on_observation), "
                           "the learned correction and the exploration noise stay held")
    residual_noise: bool = _f(
        False, "residual actors (ours, issue 14): the exploration std (init_log_std, "
        "std_final) is in units of the correction's bound, residual x v_max, instead of "
        "v_max: with residual = 0.02 and std_final = 0.05 the final noise is 0.001 of v_max, "
        "not 2.5x more than the correction can reach; the advantages then score deviations "
        "the correction can make, rather than push it to its bound")
    law_per_scenario: bool = _f(
        False, "residual actors (ours, issue 14): the law's tau and v_max are each "
        "scenario's own drones' (in training the active pool member's, in evaluation the "
        "scenario's, in flight control.law_tau), as the classical controllers take them; "
        "false: the first pool member's for every scenario, saved with the weights")
    reward_error: Literal["squared", "linear"] = _f(
        "squared", "the formation term of the reward: squared, the paper's -e_i^2 / T_max; "
        "linear (ours, issue 14): -e_i / T_max, so that a follower metres off (a blackout, "
        "a randomised pool's hardest members) does not outweigh the centimetres of the "
        "rest by orders of magnitude")
    log_every: int = _f(1, "write a CSV row every this many updates", ge=1)

    @model_validator(mode="after")
    def _consistent(self) -> PPOConfig:
        if not self.std_final <= math.exp(self.init_log_std):
            raise ValueError(f"config field 'std_final': must be 0 (off) or in (0, "
                             f"exp(init_log_std) = {math.exp(self.init_log_std):.4g}], "
                             f"got {self.std_final}")
        if self.aux_coef > 0 and self.fuse != "estimate":
            raise ValueError("config field 'aux_coef': > 0 trains the link readout, which "
                             f"needs fuse = 'estimate' (fuse is {self.fuse!r})")
        if self.memory_source != "own" and not self.memory:
            raise ValueError(f"config field 'memory_source': {self.memory_source!r} fills the "
                             "leader memory, so it needs memory = true")
        if self.leader_acc and not self.memory:
            raise ValueError("config field 'leader_acc': its columns come after the leader "
                             "memory's, so it needs memory = true")
        if self.residual_source == "memory" and not (self.memory and self.residual > 0):
            raise ValueError("config field 'residual_source': 'memory' puts the residual law on "
                             "the leader memory, so it needs memory = true and residual > 0")
        if self.correction != "always" and not self.residual > 0:
            raise ValueError(f"config field 'correction': {self.correction!r} gates the residual "
                             f"actor's correction, so it needs residual > 0 (residual is "
                             f"{self.residual})")
        if self.correction == "stale" and not self.memory:
            raise ValueError("config field 'correction': 'stale' reads the leader memory's age, "
                             "so it needs memory = true")
        if self.residual_noise and not self.residual > 0:
            raise ValueError("config field 'residual_noise': scales the exploration by the "
                             f"residual's bound, so it needs residual > 0 (residual is "
                             f"{self.residual})")
        if self.law_per_scenario and not self.residual > 0:
            raise ValueError("config field 'law_per_scenario': sets the residual actor's law "
                             f"constants, so it needs residual > 0 (residual is {self.residual})")
        if self.law_refresh and not self.residual > 0:
            raise ValueError("config field 'law_refresh': refreshes the residual actor's law, "
                             f"so it needs residual > 0 (residual is {self.residual})")
        if self.memory_fuse == "gate" and not (self.memory and self.fuse == "estimate"):
            raise ValueError("config field 'memory_fuse': 'gate' blends the leader memory "
                             "into the link estimate, so it needs memory = true and fuse = "
                             f"'estimate' (memory is {self.memory}, fuse {self.fuse!r})")
        return self


class SACConfig(_Config):
    """SAC (attention-free by default) for the paper's SAC column."""

    algo: Literal["sac"] = _f("sac", "the trainer (recorded so a run resumes with it)")
    encoder: Encoder = _f("flatten", "neighbour encoder: flatten (the paper's SAC has no "
                          "attention; alias mlp) | gat | gat-sigmoid | entity")
    n_envs: int = _f(16, "parallel environments (ours)", ge=1, le=65_536)
    batch_size: int = _f(1024, "minibatch size", ge=1, le=10**7)
    buffer_size: int = _f(10240, "replay size (agent-steps): the Table's buffer size; its "
                          "'Replay size 1000' cannot feed 1024-sample batches, so we read it "
                          "as ML-Agents' buffer_init_steps (see warmup_steps)", ge=1, le=10**8)
    lr: float = _f(3e-4, "Adam learning rate (linear decay like PPO)", ge=0.0, le=1.0)
    gamma: float = _f(0.99, "discount factor", ge=0.0, le=1.0)
    tau: float = _f(0.005, "target-network interpolation factor", ge=0.0, le=1.0)
    steps_per_update: float = _f(10.0, "agent-steps collected per gradient update "
                                 "(ML-Agents' steps_per_update)", ge=1e-3, le=1e6)
    init_entcoef: float = _f(0.5, "initial entropy coefficient (learned, target -|A|)",
                             ge=1e-8, le=1e6)
    normalize: bool = _f(True, "running observation normalisation of the actor's and the "
                         "critics' inputs, PPO's normaliser (ours; off in runs before "
                         "issue 13, so that PPO and SAC compare with the same mechanism)")
    warmup_steps: int = _f(1000, "agent-steps of uniform random actions before learning "
                           "(ML-Agents' buffer_init_steps; the Table's 'Replay size 1000')",
                           ge=0, le=10**12)
    log_every: int = _f(20, "write a CSV row every this many simulator steps", ge=1)


TrainConfig = PPOConfig | SACConfig
CONFIGS: dict[str, type[PPOConfig] | type[SACConfig]] = {"ppo": PPOConfig, "sac": SACConfig}


def config_help(cls: type[_Config]) -> dict[str, str]:
    return {name: f.description or "" for name, f in cls.model_fields.items()}


def _describe(err: dict, cls: type[_Config]) -> str:
    field = ".".join(str(p) for p in err["loc"]) or "config"
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "value_error":  # a model-level rule: the message names its field
        return msg
    if err["type"] == "extra_forbidden":
        return (f"config field '{field}': unknown field, got {err.get('input')!r} (the "
                f"{cls.__name__} fields are listed by --help-config)")
    if err["type"] == "literal_error" and field == "algo":
        return (f"config field 'algo': this run is {cls.model_fields['algo'].default!r}, "
                f"got {err.get('input')!r} (a {err.get('input')} run needs --algo "
                f"{err.get('input')})")
    hint = ""
    if err["type"] == "literal_error" and field == "encoder":
        hint = " ('mlp' is accepted as the old name of 'flatten')"
    return f"config field '{field}': {msg}, got {err.get('input')!r}{hint}"


def _removed_note(errors: list[dict]) -> str:
    """One pointer to the pre-lean commit, when an error may come from a removed option."""
    if any(e["type"] == "extra_forbidden" or (e["type"] == "literal_error"
                                               and e["loc"][:1] in (("encoder",), ("fuse",)))
           for e in errors):
        return (f" (an option or value removed from the lean core still runs at commit "
                f"{PRE_LEAN_COMMIT}, docs/design.md; scripts/upgrade_run_config.py updates a "
                "run made before it)")
    return ""


def config_from_dict(cls: type[_Config], d: dict) -> Any:
    """Build and check ``cls`` from a dict (``--set`` overrides or a saved config)."""
    if not isinstance(d, dict):
        raise ConfigError(f"config: expected a table of fields, got {type(d).__name__}")
    try:
        return cls.model_validate(d)
    except ValidationError as exc:
        errors = exc.errors()
        raise ConfigError("; ".join(_describe(e, cls) for e in errors)
                          + _removed_note(errors)) from None


#: Fields added after runs were saved without them, each with the value that reproduces
#: what the code that wrote such a run did (a run resumes as it started).
ADDED_LATER: dict[str, dict[str, Any]] = {"ppo": {"sim": "eager", "stagger": False},
                                          "sac": {"sim": "eager", "normalize": False}}


def saved_config_from_dict(d: dict) -> TrainConfig:
    """A run's ``config.json``: the trainer named by its ``algo`` (configs written before
    ``algo`` was recorded: SAC when it has ``tau``); a field it lacks because it was added
    later takes the value of :data:`ADDED_LATER`, not today's default."""
    if not isinstance(d, dict):
        raise ConfigError(f"config.json: expected a table of fields, got {type(d).__name__}")
    algo = d.get("algo", "sac" if "tau" in d else "ppo")
    if algo not in CONFIGS:
        raise ConfigError(f"config field 'algo': must be one of {', '.join(CONFIGS)}, "
                          f"got {algo!r}")
    return config_from_dict(CONFIGS[algo], {**ADDED_LATER[algo], **d, "algo": algo})


def config_to_dict(cfg: _Config) -> dict:
    return cfg.model_dump()
