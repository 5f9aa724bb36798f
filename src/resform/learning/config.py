"""Typed training configurations; every field carries its help string.

The defaults are the paper's Table I (ML-Agents PPO / SAC) where it gives a value, and the
ML-Agents behaviour of PAPER-NOTES section 5 otherwise. Deviations are marked "(ours)".
"""

from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any


def _f(default: Any, help: str) -> Any:  # noqa: A002 - mirrors argparse
    return field(default=default, metadata={"help": help})


@dataclass
class PPOConfig:
    """PPO on the batched simulator, one policy shared by every follower."""

    scenario: str = _f("train-tilt30", "training scenario: built-in name (train-tilt30, the "
                       "shipped policies'; train-tilt, 15 deg copies; train, the paper's "
                       "planar pool) or TOML file")
    encoder: str = _f("gat", "neighbour encoder: gat | gat-sigmoid | gat-linear | entity | "
                      "mlp (attention-free)")
    critic_encoder: str = _f("", "the critic's encoder when it differs from the actor's "
                             "(empty: the same; an ablation)")
    total_steps: int = _f(3_000_000, "agent-steps (follower decisions) to train for")
    seed: int = _f(0, "seed of the network init, the simulator and the action sampling")
    n_envs: int = _f(16, "parallel environments (each with F followers) (ours)")
    horizon: int = _f(128, "time horizon: decisions per env per rollout; the trace is cut "
                      "and bootstrapped with V(next) there")
    decision_period: int = _f(5, "simulator steps each action is held (ML-Agents' "
                              "DecisionRequester default 5: 10 Hz decisions at dt = 0.02)")
    batch_size: int = _f(1024, "minibatch size (agent-steps)")
    epochs: int = _f(3, "passes over each rollout buffer")
    lr: float = _f(3e-4, "Adam learning rate (decays linearly to 1e-10)")
    lr_schedule: str = _f("linear", "linear | constant (applies to lr, clip and entropy)")
    gamma: float = _f(0.99, "discount factor")
    gae_lambda: float = _f(0.95, "GAE lambda")
    clip_eps: float = _f(0.2, "PPO clip epsilon, also the value-clip range (decays to 0.1)")
    entropy_beta: float = _f(0.01, "entropy bonus (decays to 1e-5)")
    value_coef: float = _f(0.5, "weight of the value loss")
    max_grad_norm: float = _f(0.5, "global gradient-norm clip; 0 disables (ours)")
    hidden: int = _f(256, "units in each of the two hidden layers")
    normalize: bool = _f(True, "running observation normalisation (ML-Agents' normalize "
                         "option; on, see docs/design.md)")
    init_log_std: float = _f(math.log(1.0 / 3.0), "initial log-std of the Gaussian policy "
                             "(ML-Agents' std 1 on its [-3, 3] action scale)")
    std_final: float = _f(0.0, "exploration schedule (ours): when > 0 the policy's std is "
                          "capped by a bound falling linearly from exp(init_log_std) at the "
                          "start to std_final at the end of training (the learned log-std "
                          "moves freely below it; in practice the cap binds throughout, "
                          "which makes the entropy bonus inert); 0: ML-Agents' learned std")
    mode_grad: str = _f("sum", "gradient of a minibatch: sum (the usual loss) | project "
                        "(the jammed decisions' part projected off the linked part where "
                        "they conflict, one-way PCGrad; ours)")
    encoder_lr_scale: float = _f(1.0, "learning rate of the encoders' parameters relative to "
                                 "lr (ours)")
    adv_norm: str = _f("batch", "advantage normalisation: batch (ML-Agents) | per-mode "
                       "(separately over jammed and linked decisions; ours)")
    attack_start: float = _f(0.0, "attack curriculum: no attacked episode before this "
                             "fraction of training (ours)")
    attack_ramp: float = _f(0.0, "attack curriculum: then the attackers' per-episode target "
                            "probability ramps linearly from 0 to its scenario value over "
                            "this fraction of training; 0 = at once (ours)")
    fuse: str = _f("concat", "how the encoder output meets o1: concat (the paper's "
                   "MLP(o1 || s')) | fill (a jammed follower's blanked link fields are "
                   "replaced by a learned readout of s'; ours) | fill-linear (the GAT's "
                   "readout reads its aggregate before the sigmoid; ours) | estimate (the "
                   "encoder estimates the link fields, the trunk acts on o1 alone, a jammed "
                   "follower on its estimate as if linked; ours)")
    aux_coef: float = _f(0.0, "weight of the link estimator's auxiliary loss (needs a fill "
                         "fuse): the readout of s' regresses the true slot error and leader "
                         "velocity from the neighbours, on every follower's data as if "
                         "jammed; 0 disables (ours)")
    jammed_policy_loss: bool = _f(True, "jammed decisions count in the actor's clipped "
                                  "surrogate; off, the actor learns from linked decisions only "
                                  "(with fuse = estimate the jammed follower then runs the "
                                  "linked controller on an estimate trained by the auxiliary "
                                  "loss alone; ours)")
    aux_data: str = _f("all", "the auxiliary loss's samples: all (every follower's data, as "
                       "if jammed) | jammed (the jammed decisions only: the conditions the "
                       "estimate is used in, neighbours that hold their slots) (ours)")
    norm_groups: str = _f("axis", "normaliser statistics per column (axis) or shared by the "
                          "three axes of each vector (vector, ours)")
    encoder_dim: int = _f(0, "width of the attention encoders (0: 64 for the GAT, 128 for "
                          "the entity encoder; the flatten encoder ignores it) (ours)")
    input_init: str = _f("joint", "init of the trunk's first layer: joint (PyTorch default over "
                         "o1 || s') | per-group (own bound per input group, ours)")
    checkpoints: int = _f(10, "checkpoints written over the run (plus the final one)")
    threads: int = _f(0, "torch intra-op threads; 0 keeps torch's default")
    log_every: int = _f(1, "write a CSV row every this many updates")

    @property
    def buffer_note(self) -> str:
        return "buffer = n_envs x followers x horizon agent-steps per update"


@dataclass
class SACConfig:
    """SAC (attention-free by default) for the paper's SAC column."""

    scenario: str = _f("train-tilt30", "training scenario: built-in name (train-tilt30, the "
                       "shipped policies'; train-tilt, 15 deg copies; train, the paper's "
                       "planar pool) or TOML file")
    encoder: str = _f("mlp", "neighbour encoder: mlp (the paper's SAC has no attention)")
    total_steps: int = _f(3_000_000, "agent-steps to train for")
    seed: int = _f(0, "seed")
    n_envs: int = _f(16, "parallel environments (ours)")
    decision_period: int = _f(5, "simulator steps each action is held (as PPO)")
    batch_size: int = _f(1024, "minibatch size")
    buffer_size: int = _f(10240, "replay size (agent-steps): the Table's buffer size; its "
                          "'Replay size 1000' cannot feed 1024-sample batches, so we read it "
                          "as ML-Agents' buffer_init_steps (see warmup_steps)")
    lr: float = _f(3e-4, "Adam learning rate (linear decay like PPO)")
    gamma: float = _f(0.99, "discount factor")
    tau: float = _f(0.005, "target-network interpolation factor")
    steps_per_update: float = _f(10.0, "agent-steps collected per gradient update "
                                 "(ML-Agents' steps_per_update)")
    init_entcoef: float = _f(0.5, "initial entropy coefficient (learned, target -|A|)")
    warmup_steps: int = _f(1000, "agent-steps of uniform random actions before learning "
                           "(ML-Agents' buffer_init_steps; the Table's 'Replay size 1000')")
    hidden: int = _f(256, "units in each of the two hidden layers")
    checkpoints: int = _f(10, "checkpoints written over the run")
    threads: int = _f(0, "torch intra-op threads; 0 keeps torch's default")
    log_every: int = _f(20, "write a CSV row every this many simulator steps")


def config_help(cls: type) -> dict[str, str]:
    return {f.name: f.metadata.get("help", "") for f in fields(cls)}


def config_from_dict(cls: type, d: dict) -> Any:
    """Build ``cls`` from a dict, rejecting unknown keys and wrong types clearly."""
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for k, v in d.items():
        if k not in known:
            raise ValueError(f"config: unknown field '{k}'")
        f = known[k]
        default = f.default if f.default is not MISSING else None
        if default is not None and not isinstance(v, type(default)) and not (
                isinstance(default, float) and isinstance(v, int)):
            raise ValueError(f"config field '{k}': expected {type(default).__name__}, "
                             f"got {type(v).__name__}")
        kwargs[k] = float(v) if isinstance(default, float) else v
    return cls(**kwargs)


def config_to_dict(cfg: Any) -> dict:
    return asdict(cfg)


def net_options(cfg: PPOConfig) -> dict[str, Any]:
    """The actor/critic network options of a PPO config (see ``EncodedMLP``)."""
    return {"input_init": cfg.input_init, "encoder_dim": cfg.encoder_dim,
            "norm_groups": cfg.norm_groups, "fuse": cfg.fuse}
