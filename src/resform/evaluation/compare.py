"""``resform compare``: the comparison protocol (issue 13), every variant trained and judged alike.

The protocol, all of it here:

1. **Variants.** Reinforcement learners (``VARIANTS``): encoder ``gat`` / ``entity`` /
   ``flatten`` x head ``concat`` (the paper's) / ``estimate`` + auxiliary loss (ours), PPO,
   and SAC with the flatten encoder, all on ``train-tilt30`` with the same agent-step budget
   (``--steps``, default 3 M) and the same rollout layout (``LAYOUT``); issue 14's pair
   ``gat-memory`` (the leader memory, ``PPOConfig.memory``) and ``gat-estimate-blackout``
   (the same without it) train on ``train-blackout`` instead, ``gat-memory-tilt30`` is
   ``gat-estimate`` with the memory, and ``gat-residual`` is
   ``gat-estimate`` with the residual actor (``PPOConfig.residual``), and ``gat-dr`` is
   ``gat-memory`` on the randomised pool ``train-dr``, ``gat-residual-dr`` ``gat-residual``
   with the memory on it, ``gat-dr-linear`` ``gat-dr`` with the linear error reward, and
   ``gat-gate-tilt30`` / ``gat-gate-dr`` ``gat-memory-tilt30`` / ``gat-dr`` with the gated
   memory (``PPOConfig.memory_fuse = "gate"``), ``gat-relay-tilt30`` / ``gat-relay-dr`` the
   same with the memory filled by the neighbours' relayed estimates
   (``PPOConfig.memory_source = "relay"``), ``gat-relay-res02-tilt30`` /
   ``gat-relay-res10-tilt30`` ``gat-relay-tilt30`` through the residual actor with a
   correction of at most 0.02 / 0.1, ``gat-relay-acc-tilt30`` /
   ``gat-relay-acc-res02-tilt30`` ``gat-relay-tilt30`` / ``gat-relay-res02-tilt30`` with the
   leader acceleration in o1 (``PPOConfig.leader_acc``), and ``gat-relay-acc-dr`` /
   ``gat-relay-acc-res02-dr`` their partners on ``train-dr``, ``gat-relay-ref-dr``
   ``gat-relay-acc-res02-dr`` on the velocity-reference law (``PPOConfig.residual_law``),
   ``gat-relay-ref-fresh-dr`` that with its law refreshed between decisions
   (``PPOConfig.law_refresh``), and ``gat-relay-ref-mem-fresh-dr`` that with the law on
   the relayed memory (``PPOConfig.residual_source``).
   Beside them, rows that use no reinforcement learning: ``est-<encoder>`` (the
   displacement law on a link estimator fitted by regression,
   ``resform.learning.estimator``, one fit per grid point and seed) and the
   learning-free ``nbr-displacement``, ``pred-displacement``, ``relay-displacement``,
   ``relay-reference`` and ``relay-sensed`` (one row each, no seeds). The later
   ``train-dr`` variants (``gat-relay-law-*``, ``gat-relay-sensed-*``) are defined, each
   with its reason, beside ``VARIANTS`` below.
2. **Tuning** (``GRIDS``, chosen once before any run, one grid of four points per
   algorithm): PPO learning rate x ``std_final``, SAC learning rate x initial entropy
   coefficient, the estimator's fit learning rate x epochs. Two stages, so that the full
   protocol fits a night: every grid point trains the first two seeds (``TUNE_SEEDS``);
   the point selected on them trains the remaining seeds. Every RL trial is a ``resform
   sweep`` run directory under ``DIR/<variant>/trials/``, every estimator fit a
   ``resform train-estimator`` directory ``DIR/<variant>/<seed>__<point>/`` (resumable:
   rerun the command).
3. **Selection on the validation set only**: each trial flies the twelve ``val-XX``
   scenarios (``docs/scenarios.md``) at evaluation seed ``VALIDATION_SEED``; a variant's
   grid point is the one with the lowest mean over its tuning seeds of the mean e_f. The
   *seed rule* of the shipped policies uses the same numbers: among the selected point's
   seeds, the one with the lowest validation mean (``pick``).
4. **Evaluation on data nothing was tuned on**: the selected point's seeds fly the seven
   missions and the robustness matrix's quick cells at ``EVALUATION_SEED`` (used nowhere
   in training or selection).
5. **Report**: mean and 95 % confidence interval (Student t over training seeds) of e_f and
   cr per variant and mission or cell: ``DIR/compare.json``, ``DIR/compare.md``,
   ``DIR/figures/compare_missions.png`` and ``compare_robustness.png``. Two variants
   differ only where their intervals do not overlap; the report says which. A
   learning-free row is a point (no interval).

Locally the trials train seed-major (every variant's first seed, then every variant's
second, ...), so a run stopped early has evenly many seeds per variant; ``--no-train``
reports what is done so far (``complete: false`` and the seeds each variant has). Every
evaluation is cached in ``DIR/evals/`` (keyed by the scenarios, episodes, seed and the
policy file), so a rerun only evaluates what is new.

``--quick`` (CI): every variant and row, one grid point, two seeds, a few hundred
agent-steps of training on a tiny layout, two validation scenarios, two missions and two
cells, one episode each: it checks the machinery, and its numbers mean nothing.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from resform.evaluation.robustness import build_cells
from resform.simulation.scenario import (
    BUILTIN_MISSIONS,
    VALIDATION_SCENARIOS,
    load_scenario,
    validate_scenario_dict,
)

#: The reinforcement learners: trainer and config fields on top of ``LAYOUT``.
VARIANTS: dict[str, dict[str, Any]] = {
    "gat-concat": {"algo": "ppo", "encoder": "gat", "fuse": "concat"},
    "gat-estimate": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0},
    "entity-concat": {"algo": "ppo", "encoder": "entity", "fuse": "concat"},
    "entity-estimate": {"algo": "ppo", "encoder": "entity", "fuse": "estimate",
                        "aux_coef": 1.0},
    "flatten-concat": {"algo": "ppo", "encoder": "flatten", "fuse": "concat"},
    "flatten-estimate": {"algo": "ppo", "encoder": "flatten", "fuse": "estimate",
                         "aux_coef": 1.0},
    # the paper's SAC column, now with PPO's observation normalisation and budget
    "sac-flatten": {"algo": "sac", "encoder": "flatten", "normalize": True},
    # issue 14: leader memory, and its control without memory, on the blackout pool
    # (train-tilt30 + whole-swarm bursts); these two differ in `memory` only
    "gat-estimate-blackout": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                              "aux_coef": 1.0, "scenario": "train-blackout"},
    "gat-memory": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                   "memory": True, "scenario": "train-blackout"},
    # issue 14: the memory on gat-estimate's own pool (after the blackout pool was found
    # to ruin training, docs/design.md); it differs from gat-estimate in memory only
    "gat-memory-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                          "aux_coef": 1.0, "memory": True},
    # issue 14: the displacement law plus a correction of at most 0.3 v_max (chosen once,
    # before any run), on gat-estimate's pool; it differs from gat-estimate in that only
    "gat-residual": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                     "residual": 0.3},
    # issue 14's general policy: gat-memory on the randomised pool train-dr. Eager: the
    # pool's 20 members would take about 20 min of compiling per trial (the quadrotor's
    # step 2.3 min), which the compiled step's speed-up at 16 environments does not repay.
    "gat-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
               "memory": True, "scenario": "train-dr", "sim": "eager"},
    # issue 14's second candidate for the general policy (added before either trained):
    # gat-residual with the memory on train-dr, so that a jammed follower with no linked
    # neighbour flies the law on the readout's blend of memory and neighbours. gat-dr and
    # it are chosen between on the validation set only.
    "gat-residual-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                        "aux_coef": 1.0, "memory": True, "residual": 0.3,
                        "scenario": "train-dr", "sim": "eager"},
    # after both DR candidates held about 0.5 m everywhere: gat-dr with the linear error
    # reward (PPOConfig.reward_error), its one difference from gat-dr
    "gat-dr-linear": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                      "memory": True, "scenario": "train-dr", "sim": "eager",
                      "reward_error": "linear"},
    # after the memory in the trunk cost learning even on train-tilt30: the gated memory
    # (PPOConfig.memory_fuse = "gate"; the trunk sees o1's ten columns, the memory enters
    # the link estimate only). Each differs from its partner in the gate only:
    # gat-gate-tilt30 from gat-memory-tilt30, gat-gate-dr from gat-dr.
    "gat-gate-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                        "memory": True, "memory_fuse": "gate"},
    "gat-gate-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                    "memory": True, "memory_fuse": "gate", "scenario": "train-dr",
                    "sim": "eager"},
    # issue 14's multi-hop for the learner: the gated memory filled by the relay of
    # relay-displacement (PPOConfig.memory_source = "relay"); each differs from its gated
    # partner in the memory's source only
    "gat-relay-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                         "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                         "memory_source": "relay"},
    "gat-relay-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                     "memory": True, "memory_fuse": "gate", "memory_source": "relay",
                     "scenario": "train-dr", "sim": "eager"},
    # issue 14's linked precision: gat-relay-tilt30 acting through the residual actor with a
    # small bound, so that the law on the relayed estimate sets the formation and the net
    # can bias it by little (a saturated correction d holds a steady slot error of
    # d v_max / (tau k_p): 0.1 m at d = 0.02, 0.5 m at d = 0.1; both bounds written before
    # any run, chosen between on the validation set). Each differs from gat-relay-tilt30
    # in the residual only.
    "gat-relay-res02-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                               "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                               "memory_source": "relay", "residual": 0.02},
    "gat-relay-res10-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                               "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                               "memory_source": "relay", "residual": 0.1},
    # after gat-relay-res02-tilt30 flew 0.58 m on the unattacked Circle: the law lacked the
    # leader-acceleration feed-forward (a steady |a_1| / k_p), which o1 does not carry and
    # a 0.02 bound cannot supply. PPOConfig.leader_acc gives the policy the acceleration the
    # follower knows (the link's, or the remembered / relayed turn's): to the trunk alone
    # (gat-relay-acc-tilt30) and also as the residual law's feed-forward
    # (gat-relay-acc-res02-tilt30); each differs from its partner above in leader_acc only.
    "gat-relay-acc-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                             "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                             "memory_source": "relay", "leader_acc": True},
    "gat-relay-acc-res02-tilt30": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                                   "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                                   "memory_source": "relay", "leader_acc": True,
                                   "residual": 0.02},
    # their train-dr partners (gat-relay-dr + leader_acc, and + residual 0.02); only the
    # one whose tilt30 partner has the lower validation mean trains (docs/design.md)
    "gat-relay-acc-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                         "memory": True, "memory_fuse": "gate", "memory_source": "relay",
                         "leader_acc": True, "scenario": "train-dr", "sim": "eager"},
    "gat-relay-acc-res02-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                               "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                               "memory_source": "relay", "leader_acc": True,
                               "residual": 0.02, "scenario": "train-dr", "sim": "eager"},
    # after the displacement law under the residual random-walked its exploration noise
    # (training error 0.5 m) and its lightly damped gains (damping ratio 0.1) learned a
    # correction that cost precision: the critically damped velocity-reference law
    # (PPOConfig.residual_law = "reference", relay-reference's) under the same 0.02 bound
    # with its feed-forward; differs from gat-relay-acc-res02-dr in the law only
    "gat-relay-ref-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate", "aux_coef": 1.0,
                         "memory": True, "memory_fuse": "gate", "memory_source": "relay",
                         "leader_acc": True, "residual": 0.02, "residual_law": "reference",
                         "scenario": "train-dr", "sim": "eager"},
    # after gat-relay-ref-dr's zeroed correction still flew the unattacked Circle at 0.034 m
    # against relay-reference's 0.004: the law held over the 5-step decision costs that.
    # PPOConfig.law_refresh lets the law part follow every simulator step, the correction
    # held; differs from gat-relay-ref-dr in law_refresh only
    "gat-relay-ref-fresh-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                               "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                               "memory_source": "relay", "leader_acc": True, "residual": 0.02,
                               "residual_law": "reference", "law_refresh": True,
                               "scenario": "train-dr", "sim": "eager"},
    # after the refreshed, zeroed gat-dr still trailed relay-reference on validation (0.151
    # against 0.129), most where jammed followers fly on the learned link estimate
    # (scripts/residual_decomposition.py): the law on the relayed memory, relay-reference's,
    # the network a correction only; differs from gat-relay-ref-fresh-dr in that only
    "gat-relay-ref-mem-fresh-dr": {"algo": "ppo", "encoder": "gat", "fuse": "estimate",
                                   "aux_coef": 1.0, "memory": True, "memory_fuse": "gate",
                                   "memory_source": "relay", "leader_acc": True,
                                   "residual": 0.02, "residual_law": "reference",
                                   "residual_source": "memory", "law_refresh": True,
                                   "scenario": "train-dr", "sim": "eager"},
}
# after the shipped gat-dr (gat-relay-ref-mem-fresh-dr), its correction zeroed, still
# trailed relay-reference on validation (0.136 against 0.129; val-04, val-07, val-09):
# its o1 lacked the relayed acceleration's tangential part and the blanked link's pull
# towards the offset before any sample. memory_source = "relay-law" feeds the law
# exactly relay-reference's inputs (zeroed, the two command the same to 1e-5); it
# differs from gat-relay-ref-mem-fresh-dr in that only. Its partner also gates the
# learned correction to jammed followers (PPOConfig.correction), so that a linked one
# flies the law alone; it differs from gat-relay-law-dr in that only.
VARIANTS["gat-relay-law-dr"] = {**VARIANTS["gat-relay-ref-mem-fresh-dr"],
                                "memory_source": "relay-law"}
VARIANTS["gat-relay-law-jam-dr"] = {**VARIANTS["gat-relay-law-dr"], "correction": "jammed"}
# the shipped gat-dr (gat-relay-law-jam-dr) flew the point mass's law (tau 0.1 s, the
# pool's first member) on the pool's quadrotor members too, whose velocity loop is 5x
# slower (1 / k_vel = 0.5-0.56 s), where relay-reference takes each scenario's own: 2x
# its error on the quadrotor cells. law_per_scenario gives the residual law each
# scenario's own drones' tau and v_max, in training and evaluation; it differs from
# gat-relay-law-jam-dr in that only.
VARIANTS["gat-relay-law-jam-own-dr"] = {**VARIANTS["gat-relay-law-jam-dr"],
                                        "law_per_scenario": True}
# the shipped gat-dr's correction sat at its bound (|tanh| > 0.9) on a third to three
# fifths of the jammed rows of every validation scenario, and netted nothing: its
# exploration noise (std_final 0.05 of v_max) is 2.5x wider than the correction can reach
# (residual 0.02), so the advantages score deviations it cannot make and push it to the
# bound. residual_noise explores in the correction's own units; it differs from
# gat-relay-law-jam-own-dr in that only.
VARIANTS["gat-relay-law-jam-own-noise-dr"] = {**VARIANTS["gat-relay-law-jam-own-dr"],
                                              "residual_noise": True}
# under spoofing the link flag stays up, so the jammed-only correction never acts and the
# law flies the forged link (val-05 0.392, val-10 0.164: a third of the validation mean).
# relay-sensed (the relay trusting a range-sensed leader over the link) cut those to 0.023
# and 0.014 on validation and changed nothing else; relay-sensed-law feeds the learner
# that relay's estimate (memory columns and o1's link fields). It differs from
# gat-relay-law-jam-own-noise-dr in that only.
VARIANTS["gat-relay-sensed-jam-own-noise-dr"] = {**VARIANTS["gat-relay-law-jam-own-noise-dr"],
                                                 "memory_source": "relay-sensed-law"}
# the shipped gat-dr (gat-relay-sensed-jam-own-noise-dr) trailed its own law, relay-sensed,
# by 1.7 mm on validation and most where the link drops for a step or two (robustness
# loss = 0.3: 0.0098 against relay-reference's 0.0040; loss = 0.8: 0.0209 against
# 0.0059): its correction acts on any jammed follower, also where the estimate the law
# flies on is a step old and exact. correction = "stale" scales it by that estimate's age
# (0 fresh, 1 from correction_age = 1 s); it differs from
# gat-relay-sensed-jam-own-noise-dr in that only.
VARIANTS["gat-relay-sensed-stale-own-noise-dr"] = {
    **VARIANTS["gat-relay-sensed-jam-own-noise-dr"], "correction": "stale"}
#: The displacement law on a link estimator fitted by regression, one per encoder.
ESTIMATOR_VARIANTS: dict[str, str] = {"est-gat": "gat", "est-entity": "entity",
                                      "est-flatten": "flatten"}
#: Learning-free rows (one evaluation, no training seeds).
CLASSICAL_VARIANTS: tuple[str, ...] = ("nbr-displacement", "pred-displacement",
                                        "relay-displacement", "relay-reference",
                                        "relay-sensed", "relay-ahead", "relay-keep", "relay-reach")
ALL_VARIANTS = (*VARIANTS, *ESTIMATOR_VARIANTS, *CLASSICAL_VARIANTS)

#: The rollout layout of every variant: the trainers' defaults (PPO: the paper's
#: 12,288-step buffer as 16 environments x 128 decisions in step, the shipped recipe's).
#: 32 x 64 staggered was the first choice, dropped before any counted run: issue 11 found
#: that it changes the learning, and the shipped recipe is 16 x 128 (docs/compare.md).
LAYOUT: dict[str, dict[str, Any]] = {"ppo": {}, "sac": {}}
#: The tuning grids, one per trainer, each of four points (written before any run; the
#: estimator's on 2026-12-24, before any of its points beyond the recipe's ran: the fit's
#: learning rate x its passes over the data, the recipe's 1e-3 / 10 among them).
GRIDS: dict[str, dict[str, list[Any]]] = {
    "ppo": {"lr": [3e-4, 1e-3], "std_final": [0.05, 0.1]},
    "sac": {"lr": [3e-4, 1e-3], "init_entcoef": [0.5, 0.05]},
    "estimator": {"lr": [1e-3, 3e-3], "epochs": [10, 30]},
}
SEEDS = (0, 1, 2, 3, 4)
TUNE_SEEDS = 2  # the first this many seeds train every grid point
STEPS = 3_000_000
VALIDATION_SEED = 500
EVALUATION_SEED = 1000
EPISODES = 10


@dataclass(frozen=True)
class Protocol:
    """What one ``resform compare`` run does (the defaults are the protocol above)."""

    variants: tuple[str, ...] = ALL_VARIANTS
    grids: dict[str, dict[str, list[Any]]] = field(default_factory=lambda: copy.deepcopy(GRIDS))
    seeds: tuple[int, ...] = SEEDS
    tune_seeds: int = TUNE_SEEDS
    steps: int = STEPS
    layout: dict[str, dict[str, Any]] = field(default_factory=lambda: copy.deepcopy(LAYOUT))
    estimator: dict[str, Any] = field(default_factory=dict)  # EstimatorConfig fields
    validation: tuple[str, ...] = VALIDATION_SCENARIOS
    missions: tuple[str, ...] = BUILTIN_MISSIONS
    cells: tuple[str, ...] | None = None  # robustness axes (None: every quick cell)
    episodes: int = EPISODES
    episode_steps: int | None = None  # shorten every evaluation episode (quick)

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def quick_protocol() -> Protocol:
    tiny = {"n_envs": 2, "batch_size": 16, "hidden": 16}
    return Protocol(
        grids={"ppo": {"lr": [3e-4]}, "sac": {"lr": [3e-4]}, "estimator": {"lr": [1e-3]}},
        seeds=(0, 1), steps=96,
        layout={"ppo": {**tiny, "horizon": 8, "sim": "eager"},
                "sac": {**tiny, "buffer_size": 64, "warmup_steps": 16, "sim": "eager"}},
        estimator={"n_envs": 2, "episodes": 1, "epochs": 1, "batch_size": 4096},
        validation=("val-00", "val-09"), missions=("circle-no-attack", "circle"),
        cells=("dos-all", "spoof-bias"), episodes=1, episode_steps=100)


# --- statistics --------------------------------------------------------------------------

#: Student t quantile t_{0.975, df} for df = 1..30 (a hand-written table: scipy is not a
#: dependency for one function); 1.96 beyond.
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201,
         2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069,
         2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def mean_ci(values: Sequence[float], point: bool = False) -> dict[str, Any]:
    """Mean and the half-width of its 95 % Student-t interval over ``values`` (training
    seeds); ``ci95`` is ``None`` for a single value, and 0 for a ``point`` (a
    learning-free row: there are no training seeds to vary)."""
    x = np.asarray(values, dtype=float)
    n = x.size
    if n == 0 or not np.isfinite(x).all():
        raise ValueError(f"mean_ci: need finite values, got {list(values)}")
    if point and n != 1:
        raise ValueError("mean_ci: a point is one value")
    half = 0.0 if point else None
    if n > 1:
        t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
        half = float(t * x.std(ddof=1) / math.sqrt(n))
    return {"mean": float(x.mean()), "ci95": half, "n": int(n), "values": [float(v) for v in x],
            "point": point}


def overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two intervals from :func:`mean_ci` overlap (a missing interval overlaps)."""
    if a["ci95"] is None or b["ci95"] is None:
        return True
    return not (a["mean"] + a["ci95"] < b["mean"] - b["ci95"]
                or b["mean"] + b["ci95"] < a["mean"] - a["ci95"])


# --- evaluation of one controller ----------------------------------------------------------

def _scenario(source: str | dict, episode_steps: int | None):
    scen = (validate_scenario_dict(source, name=source["name"]) if isinstance(source, dict)
            else load_scenario(source))
    return scen.with_(episode_steps=episode_steps) if episode_steps else scen


def evaluate_policy(run_dir: str | None, scenarios: Sequence[str | dict], episodes: int,
                    seed: int, episode_steps: int | None = None,
                    controller: str = "policy") -> list[dict[str, float]]:
    """e_f and cr of ``controller`` (by default the policy in ``run_dir``; an
    ``est-displacement`` reads its estimator from ``run_dir``) on each scenario, one torch
    thread."""
    import torch

    from resform.evaluation.controllers import make_controller
    from resform.evaluation.rollout import run_episodes

    torch.set_num_threads(1)
    out = []
    for src in scenarios:
        scen = _scenario(src, episode_steps)
        roll = run_episodes(scen, make_controller(controller, scen, run_dir), controller,
                            episodes=episodes, seed=seed)
        s = roll.summary()
        out.append({"formation_error": s["formation_error"],
                    "collision_rate": s["collision_rate"]})
    return out


def _weights_stamp(source: str | None) -> list:
    """What identifies the weights an evaluation read (size and mtime of each file)."""
    if source is None:
        return []
    files = sorted(p for p in Path(source).rglob("*.safetensors")
                   if "checkpoints" not in p.parts)
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def cached_evaluation(cache: Path, job: Job, scenarios: Sequence[str | dict], episodes: int,
                      seed: int, episode_steps: int | None) -> list[dict[str, float]]:
    """:func:`evaluate_policy` for ``job``, read from ``cache`` when the same scenarios,
    episodes, seed and weights were evaluated before."""
    from resform.learning.checkpoint import atomic_write_text

    key = hashlib.sha256(json.dumps(
        [list(scenarios), episodes, seed, episode_steps, job.controller,
         _weights_stamp(job.source)], sort_keys=True).encode()).hexdigest()[:16]
    path = cache / job.variant / f"{job.name}.json"
    store: dict[str, Any] = {}
    if path.is_file():
        try:
            store = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            # a cache can always be rebuilt: a truncated file is recomputed, not fatal
            print(f"compare: ignoring the unreadable evaluation cache {path} ({exc})",
                  file=sys.stderr)
        if not isinstance(store, dict):
            store = {}
    if key not in store:
        store[key] = evaluate_policy(job.source, scenarios, episodes, seed, episode_steps,
                                     controller=job.controller)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(store, indent=1))
    return store[key]


# --- the jobs: what each variant trains -----------------------------------------------------

@dataclass
class Job:
    """One training seed (and grid point) of one variant, or a learning-free row."""

    variant: str
    name: str
    seed: int | None
    point: str  # the grid point as sorted JSON ("{}" without a grid)
    source: str | None  # the run or estimator directory evaluated
    controller: str
    trial: Any = None  # the sweep Trial of a reinforcement learner

    def done(self) -> bool:
        from resform.learning import sweep
        from resform.learning.estimator import ESTIMATOR_FILE

        if self.trial is not None:
            return sweep.initial_row(self.trial)["status"] == "done"
        if self.controller == "est-displacement":
            return (Path(self.source) / ESTIMATOR_FILE).is_file()
        return True


def _point(overrides: dict[str, Any]) -> str:
    return json.dumps(overrides, sort_keys=True)


def variant_kind(v: str) -> str:
    if v in VARIANTS:
        return "rl"
    if v in ESTIMATOR_VARIANTS:
        return "estimator"
    if v in CLASSICAL_VARIANTS:
        return "classical"
    raise ValueError(f"compare: unknown variant {v!r} (known: {', '.join(ALL_VARIANTS)})")


def rl_trials(out: Path, proto: Protocol, v: str, seeds: Sequence[int],
              grid: dict[str, list[Any]] | None = None) -> list:
    """The sweep trials of RL variant ``v`` for ``seeds`` on ``grid`` (default its
    algorithm's whole grid); configs checked, nothing created."""
    from resform.learning import sweep

    spec = dict(VARIANTS[v])
    algo = spec.pop("algo")
    base = {**proto.layout.get(algo, {}), **spec, "total_steps": proto.steps}
    return sweep.plan_trials(out / v, algo, base, list(seeds),
                             proto.grids[algo] if grid is None else grid)


def jobs_for(out: Path, proto: Protocol, v: str, seeds: Sequence[int],
             grid: dict[str, list[Any]] | None = None) -> list[Job]:
    kind = variant_kind(v)
    if kind == "rl":
        return [Job(v, t.name, t.seed, _point(t.overrides), t.run_dir, "policy", t)
                for t in rl_trials(out, proto, v, seeds, grid)]
    if kind == "estimator":
        return estimator_jobs(out, proto, v, seeds, grid)
    return [Job(v, "fixed", None, "{}", None, v)]


def full_grid(proto: Protocol, v: str) -> dict[str, list[Any]]:
    """The tuning grid of trained variant ``v``: its algorithm's, or the estimator's."""
    if variant_kind(v) == "estimator":
        return estimator_grid(proto)
    return proto.grids[VARIANTS[v]["algo"]]


def estimator_grid(proto: Protocol) -> dict[str, list[Any]]:
    """The estimator rows' grid (``EstimatorConfig`` fields); none in a report written
    before it existed: the recipe alone."""
    return proto.grids.get("estimator", {})


def estimator_jobs(out: Path, proto: Protocol, v: str, seeds: Sequence[int],
                   grid: dict[str, list[Any]] | None = None) -> list[Job]:
    """One fit per grid point x seed of estimator row ``v`` (default the protocol's whole
    estimator grid), each config checked (a bad value names its field and point), in
    ``DIR/<variant>/<seed>__<point>/`` named as the sweep names its trials."""
    from resform.learning.estimator import estimator_config
    from resform.learning.sweep import trial_name

    grid = estimator_grid(proto) if grid is None else grid
    jobs = []
    for values in itertools.product(*grid.values()):
        overrides = dict(zip(grid, values, strict=True))
        for s in seeds:
            estimator_config({**proto.estimator, **overrides, "encoder": ESTIMATOR_VARIANTS[v],
                              "seed": s})
            name = trial_name(s, overrides)
            jobs.append(Job(v, name, s, _point(overrides), str((out / v / name).resolve()),
                            "est-displacement"))
    return jobs


def train_job(out: Path, proto: Protocol, job: Job, all_jobs: Sequence[Job],
              progress: bool) -> None:
    """Train ``job`` unless done (an RL trial through its variant's sweep, so that the
    sweep's summary.json lists every trial of the variant)."""
    if job.done():
        return
    if job.trial is not None:
        from resform.learning import sweep

        trials = [j.trial for j in all_jobs if j.variant == job.variant]
        rows = sweep.run_sweep(out / job.variant, trials, progress=progress,
                               only={job.name})
        row = next(r for r in rows if r["trial"] == job.name)
        if row["status"] != "done":
            raise RuntimeError(f"compare: {job.variant} trial {job.name} {row['status']}: "
                               f"{row.get('error')} (rerun the command to resume)")
    elif job.controller == "est-displacement":
        from resform.learning.estimator import estimator_config, train_estimator

        cfg = estimator_config({**proto.estimator, **json.loads(job.point),
                                "encoder": ESTIMATOR_VARIANTS[job.variant], "seed": job.seed})
        train_estimator(cfg, Path(job.source), progress=progress)


def _train_all(out: Path, proto: Protocol, jobs: Sequence[Job], all_jobs: Sequence[Job],
               ray_address: str | None, progress: bool) -> None:
    """Train ``jobs``: on Ray, each variant's trials as one Tune run; locally seed-major."""
    if ray_address is not None:
        from resform.learning import sweep

        for v in dict.fromkeys(j.variant for j in jobs if j.trial is not None):
            names = {j.name for j in jobs if j.variant == v}
            sweep.run_sweep(out / v, [j.trial for j in all_jobs if j.variant == v],
                            ray_address=ray_address, progress=progress, only=names)
        jobs = [j for j in jobs if j.trial is None]
    order = {s: i for i, s in enumerate(proto.seeds)}
    for job in sorted(jobs, key=lambda j: order.get(j.seed, -1)):  # stable: seed-major
        train_job(out, proto, job, all_jobs, progress)


# --- the protocol --------------------------------------------------------------------------

def plan(out: Path, proto: Protocol) -> dict[str, list[Job]]:
    """Every variant's first-stage jobs (every grid point x the tuning seeds; the seeds of
    a row without a grid), configs checked; nothing is created."""
    for v in proto.variants:
        variant_kind(v)
    if len(set(proto.variants)) != len(proto.variants):
        raise ValueError(f"compare: a variant is given twice in {list(proto.variants)}")
    if proto.estimator:
        from resform.learning.estimator import estimator_config

        estimator_config({**proto.estimator, "encoder": "gat", "seed": 0})  # names a bad field
    tune = proto.seeds[:proto.tune_seeds]
    return {v: jobs_for(out, proto, v, tune if variant_kind(v) != "classical" else ())
            for v in proto.variants}


def _stats(results: dict[str, list[dict]], point: bool) -> dict[str, Any]:
    return {k: {"formation_error": mean_ci([r["formation_error"] for r in rs], point),
                "collision_rate": mean_ci([r["collision_rate"] for r in rs], point)}
            for k, rs in results.items()}


#: Protocol fields two reports must share for their variants to sit in one table: the
#: budget, layout, estimator recipe, scenarios and episodes (each variant lists its own
#: seeds, and an RL variant's grid must equal the report's grid for its algorithm).
MERGE_KEYS = ("steps", "layout", "estimator", "validation", "missions", "cells", "episodes",
              "episode_steps")


def _seeds_of(entry: dict[str, Any]) -> list[int] | None:
    seeds = entry.get("seeds")
    return seeds if seeds and all(isinstance(s, int) for s in seeds) else None


def join_seeds(here: dict[str, Any], earlier: dict[str, Any], where: str) -> dict[str, Any]:
    """One trained variant's entry from two reports with disjoint training seeds (seeds
    0-2 in one session, 3-4 in a later one whose run directories do not hold the first):
    every statistic recomputed (:func:`mean_ci`) over the union of the per-seed values,
    the validation scores joined, and the pick the seed rule's over the union. Both must
    have the same config and the same single selected grid point; ``where`` names the
    earlier file in an error."""
    a, b = _seeds_of(here), _seeds_of(earlier)
    if a is None or b is None or set(a) & set(b):
        raise ValueError(f"compare --merge {where}: seeds {b} there and {a} here are not "
                         "two disjoint sets")
    for key in ("kind", "config", "selected"):
        if here.get(key) != earlier.get(key):
            raise ValueError(f"compare --merge {where}: {key} differs "
                             f"({earlier.get(key)!r} there, {here.get(key)!r} here)")
    if len(here["validation_score"]) != 1 or len(earlier["validation_score"]) != 1:
        raise ValueError(f"compare --merge {where}: seeds are joined at one grid point only")
    seeds = sorted(a + b)

    def joined(mine: dict, theirs: dict) -> dict:
        out = {}
        for name in mine:
            out[name] = {}
            for metric in mine[name]:
                by_seed = dict(zip(a, mine[name][metric]["values"], strict=True))
                by_seed.update(zip(b, theirs[name][metric]["values"], strict=True))
                out[name][metric] = mean_ci([by_seed[s] for s in seeds])
        return out

    # per seed, in seed order (an entry's trials are in the order of its seeds)
    pairs = sorted([*zip(a, here["validation_per_trial"].items(), strict=True),
                    *zip(b, earlier["validation_per_trial"].items(), strict=True)])
    val = dict(trial for _, trial in pairs)
    best = min(val, key=val.get)
    pick = here["pick"] if best == here["pick"]["trial"] else earlier["pick"]
    return {**here, "validation_score": {next(iter(here["validation_score"])):
                                         float(np.mean(list(val.values())))},
            "validation_per_trial": val, "seeds": seeds, "pick": pick,
            "missions": joined(here["missions"], earlier["missions"]),
            "robustness": joined(here["robustness"], earlier["robustness"])}


def read_report(path: str | Path) -> dict[str, Any]:
    """An earlier ``compare.json`` for ``--merge``, with an error naming the file (and what
    is wrong) for a file that is missing, truncated or not a comparison report."""
    try:
        other = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"compare --merge {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"compare --merge {path}: not a readable JSON file ({exc})") from None
    if not (isinstance(other, dict) and isinstance(other.get("protocol"), dict)
            and isinstance(other.get("variants"), dict)
            and isinstance(other["protocol"].get("grids"), dict)
            and all(isinstance(e, dict) and "kind" in e for e in other["variants"].values())):
        raise ValueError(f"compare --merge {path}: not a resform compare.json (it needs "
                         "'protocol' with 'grids', and 'variants' with a 'kind' each)")
    unknown = sorted(set(other["variants"]) - set(ALL_VARIANTS))
    if unknown:
        raise ValueError(f"compare --merge {path}: unknown variants {unknown}")
    return other


def check_mergeable(proto: dict[str, Any], other: dict[str, Any], path: str | Path) -> None:
    """``other`` (:func:`read_report`) can join a report on protocol ``proto``
    (``Protocol.as_dict``): the same ``MERGE_KEYS``, and for each trained variant it would
    add, the same grid (its algorithm's for a reinforcement learner, ``estimator`` for an
    estimator row; a report older than the estimator grid has none, so its estimator rows,
    fitted at the recipe alone, do not join a tuned report); else a ``ValueError`` naming
    the field."""
    for key in MERGE_KEYS:
        if other["protocol"].get(key) != proto.get(key):
            raise ValueError(f"compare --merge {path}: protocol.{key} differs "
                             f"({other['protocol'].get(key)!r} there, "
                             f"{proto.get(key)!r} here)")
    for v, entry in other["variants"].items():
        if v in proto["variants"] or entry["kind"] not in ("rl", "estimator"):
            continue
        key = "estimator" if entry["kind"] == "estimator" else VARIANTS[v]["algo"]
        if other["protocol"]["grids"].get(key) != proto["grids"].get(key):
            raise ValueError(f"compare --merge {path}: {v} was tuned on "
                             f"protocol.grids.{key} = "
                             f"{other['protocol']['grids'].get(key)!r}, not "
                             f"{proto['grids'].get(key)!r}")


def merge_reports(report: dict[str, Any], earlier: Sequence[str | Path]) -> dict[str, Any]:
    """Add to ``report`` every variant of the ``earlier`` ``compare.json`` files that it
    lacks, so that a protocol run in pieces (several machines, several sessions whose run
    directories are gone) gives one table. Each earlier file must share the protocol's
    ``MERGE_KEYS`` and, for each RL variant taken, its algorithm's grid; a mismatch is an
    error naming the field. The variants taken are listed in ``report["merged"]`` with
    their file and the commit recorded there (``None`` for a report older than that
    field). A trained variant that both have with disjoint training seeds is joined
    (:func:`join_seeds`; ``report["merged"]`` lists the seeds taken); with any seed in
    common, this report's entry wins."""
    proto = report["protocol"]
    for path in earlier:
        other = read_report(path)
        check_mergeable(proto, other, path)
        for v, entry in other["variants"].items():
            mine = report["variants"].get(v)
            if (mine is not None and mine["kind"] != "classical" and _seeds_of(mine)
                    and _seeds_of(entry) and not set(mine["seeds"]) & set(entry["seeds"])):
                report["variants"][v] = join_seeds(mine, entry, str(path))
                report.setdefault("merged", {})[v] = {"file": str(path),
                                                      "commit": other.get("commit"),
                                                      "seeds": entry["seeds"]}
                continue
            if v in report["variants"] or v in proto["variants"]:
                continue  # what this run has (or was asked for) wins
            report["variants"][v] = entry
            report.setdefault("merged", {})[v] = {"file": str(path),
                                                  "commit": other.get("commit")}
            report["complete"] = report["complete"] and other.get("complete", False)
    order = {v: i for i, v in enumerate(ALL_VARIANTS)}
    report["variants"] = dict(sorted(report["variants"].items(), key=lambda kv: order[kv[0]]))
    report["missing"] = [v for v in report.get("missing", []) if v not in report["variants"]]
    if not report["missing"]:
        report.pop("missing")
    return report


def run_compare(out: Path, proto: Protocol, ray_address: str | None = None,
                progress: bool = True, train: bool = True,
                merge: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Train (or resume) every job, select on the validation set, evaluate the selection,
    and write ``compare.json``, ``compare.md`` and the figures. With ``train=False`` only
    what is already trained is selected and reported (``complete`` says whether that is
    everything). ``merge``: earlier ``compare.json`` files whose other variants join the
    report (:func:`merge_reports`)."""
    from resform.learning import sweep
    from resform.provenance import git_commit

    t0 = time.perf_counter()
    for path in merge:  # before any work: a bad --merge file must not cost the run
        check_mergeable(proto.as_dict(), read_report(path), path)
    out = Path(out).resolve()
    cache = out / "evals"
    cells = build_cells(proto.cells, quick=True)
    stage1 = plan(out, proto)
    for jobs in stage1.values():
        sweep.preflight([j.trial for j in jobs if j.trial is not None])
    first = [j for js in stage1.values() for j in js]
    if train:
        _train_all(out, proto, first, first, ray_address, progress)

    def validation(job: Job) -> float:
        res = cached_evaluation(cache, job, proto.validation, proto.episodes,
                                VALIDATION_SEED, proto.episode_steps)
        return float(np.mean([r["formation_error"] for r in res]))

    # selection (validation only), then the second stage: the chosen point, every seed
    chosen: dict[str, dict[str, Any]] = {}
    final: dict[str, list[Job]] = {}
    for v, jobs in stage1.items():
        done = [j for j in jobs if j.done()]
        if not done:
            continue
        by_point: dict[str, list[float]] = {}
        for j in done:
            by_point.setdefault(j.point, []).append(validation(j))
        scores = {p: float(np.mean(s)) for p, s in by_point.items()}
        best = min(scores, key=scores.get)
        chosen[v] = {"selected": json.loads(best), "validation_score": scores}
        if variant_kind(v) != "classical":  # the chosen point, every seed
            sel = json.loads(best)  # in the grid's own key order, so its trials keep
            grid = {k: [sel[k]] for k in full_grid(proto, v) if k in sel}  # their names
            final[v] = jobs_for(out, proto, v, proto.seeds, grid)
        else:
            final[v] = jobs
    everything = first + [j for js in final.values() for j in js if j.name not in
                          {f.name for f in stage1[j.variant]}]
    if train:
        second = [j for js in final.values() for j in js if not j.done()]
        _train_all(out, proto, second, everything, ray_address, progress)
        missing = [f"{j.variant}/{j.name}" for j in everything if not j.done()]
        if missing:
            raise RuntimeError(f"compare: not trained: {missing} (rerun the command to "
                               "resume them)")

    report: dict[str, Any] = {"protocol": proto.as_dict(), "commit": git_commit(),
                              "variants": {}, "complete": True}
    for v in proto.variants:
        jobs = [j for j in final.get(v, []) if j.done()]
        expected = len(final[v]) if v in final else len(stage1[v])
        if len(jobs) < expected or v not in final:
            report["complete"] = False
        if not jobs:
            report.setdefault("missing", []).append(v)
            continue
        val = {j.name: validation(j) for j in jobs}
        missions: dict[str, list[dict]] = {m: [] for m in proto.missions}
        cell_res: dict[str, list[dict]] = {c.name: [] for c in cells}
        for j in jobs:
            for m, r in zip(proto.missions, cached_evaluation(
                    cache, j, proto.missions, proto.episodes, EVALUATION_SEED,
                    proto.episode_steps), strict=True):
                missions[m].append(r)
            for c, r in zip(cells, cached_evaluation(
                    cache, j, [c.scenario for c in cells], proto.episodes, EVALUATION_SEED,
                    proto.episode_steps), strict=True):
                cell_res[c.name].append(r)
        point = variant_kind(v) == "classical"
        pick = min(jobs, key=lambda j: val[j.name])
        report["variants"][v] = {
            "kind": variant_kind(v), "config": VARIANTS.get(v) or ESTIMATOR_VARIANTS.get(v),
            **chosen[v], "validation_per_trial": val,
            "seeds": [j.seed for j in jobs], "pick": {"trial": pick.name, "seed": pick.seed,
                                                      "source": pick.source},
            "missions": _stats(missions, point), "robustness": _stats(cell_res, point)}
    merge_reports(report, merge)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(report, indent=1, allow_nan=False))
    write_markdown(report, out)
    write_figures(report, out)
    return report


_LABEL = {"missions": "mission", "robustness": "cell"}


def _cell(s: dict[str, Any]) -> str:
    ci = "" if s["ci95"] is None or s.get("point") else f" +- {s['ci95']:.3f}"
    return f"{s['mean']:.3f}{ci}"


def claims(report: dict[str, Any], family: str) -> list[str]:
    """``"key: a < b"`` for every pair of variants whose e_f intervals do not overlap."""
    vs = report["variants"]
    names = list(vs)
    keys = list(vs[names[0]][family]) if names else []
    out = []
    for k in keys:
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                sa, sb = vs[a][family][k]["formation_error"], vs[b][family][k]["formation_error"]
                if not overlap(sa, sb):
                    lo, hi = (a, b) if sa["mean"] < sb["mean"] else (b, a)
                    out.append(f"{k}: {lo} < {hi}")
    return out


def write_markdown(report: dict[str, Any], out: Path) -> str:
    """``compare.md``: the selection, then e_f (mean +- 95 % CI) per variant and mission or
    cell, and for each pair of variants where their intervals do not overlap."""
    vs = report["variants"]
    names = list(vs)
    lines = ["# Comparison", ""]
    if not report.get("complete", True):
        lines += ["**Partial**: not every trial of the protocol is trained; the seeds each "
                  "variant has are listed below." + (f" No trial yet: {report['missing']}."
                                                     if report.get("missing") else ""), ""]
    lines += [f"Protocol: `{json.dumps(report['protocol'])}`", ""]
    merged = report.get("merged", {})
    lines += [f"- `{v}`{' seeds ' + str(src['seeds']) if 'seeds' in src else ''} is taken "
              f"from `{src['file']}` (commit {src['commit'] or 'not recorded'})."
              for v, src in merged.items()]
    lines += [""] if merged else []
    lines += ["## Selection (validation set only)", "",
              "| variant | seeds | selected grid point | validation mean e_f per grid point "
              "| pick (seed rule) |", "| --- | --- | --- | --- | --- |"]
    for v in names:
        pts = "; ".join(f"{p}: {s:.3f}" for p, s in vs[v]["validation_score"].items())
        seeds = ",".join("-" if s is None else str(s) for s in vs[v]["seeds"])
        lines.append(f"| {v} | {seeds} | `{json.dumps(vs[v]['selected'])}` | {pts} | "
                     f"{vs[v]['pick']['trial']} |")
    for family in ("missions", "robustness"):
        keys = list(vs[names[0]][family]) if names else []
        for metric, title in (("formation_error", "e_f (m)"), ("collision_rate", "cr")):
            lines += ["", f"## {family}: {title}, mean +- 95 % CI over training seeds", "",
                      f"| {_LABEL[family]} | " + " | ".join(names) + " |",
                      "| --- |" + " --- |" * len(names)]
            for k in keys:
                lines.append(f"| {k} | " + " | ".join(
                    _cell(vs[v][family][k][metric]) for v in names) + " |")
        lines += ["", "Non-overlapping e_f intervals (the only differences claimed):", ""]
        lines += [f"- {c}" for c in claims(report, family)] or ["- none"]
    text = "\n".join(lines) + "\n"
    (out / "compare.md").write_text(text)
    return text


def write_figures(report: dict[str, Any], out: Path) -> list[Path]:
    """One figure per family: every variant's mean and interval, per mission or cell."""
    from resform.evaluation.figures import _new_figure, _save

    vs = report["variants"]
    names = list(vs)
    made = []
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for family in ("missions", "robustness"):
        keys = list(vs[names[0]][family]) if names else []
        fig = _new_figure((max(6.0, 0.6 * len(keys) * max(len(names), 1) / 2), 3.6))
        ax = fig.add_subplot()
        width = 0.8 / max(len(names), 1)
        for j, v in enumerate(names):
            st = [vs[v][family][k]["formation_error"] for k in keys]
            x = np.arange(len(keys)) + (j - (len(names) - 1) / 2) * width
            ax.errorbar(x, [s["mean"] for s in st],
                        yerr=[s["ci95"] or 0.0 for s in st], fmt="o", ms=3, capsize=2,
                        label=v)
        ax.set_xticks(np.arange(len(keys)), keys, rotation=30, fontsize=6, ha="right")
        ax.set_ylabel("formation error (m)")
        ax.set_title(f"{family}: mean and 95 % CI over training seeds", fontsize=8)
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        made.append(_save(fig, out / "figures" / f"compare_{family}.png"))
    return made
