"""TorchRL's multi-agent PPO (MAPPO, or IPPO) on our environment, against our flatten PPO.

Issue 11, item 5 (``docs/torchrl.md`` has the results and the reading). Needs the extra:
``pip install -e '.[torchrl]'``. Three subcommands::

    # train (resumable: run it again with the same --out to go on from the checkpoint;
    # --stop-after N stops once N agent-steps are done, with a checkpoint)
    python scripts/compare_torchrl.py train --out runs/torchrl/trl_seed0 --seed 0
    # the final policies of both learners on the seven missions (our run_episodes)
    python scripts/compare_torchrl.py eval --torchrl runs/torchrl/trl_seed0 \
        --ours runs/torchrl/ours_seed0 --out runs/torchrl/eval.json
    # both learning curves in one figure
    python scripts/compare_torchrl.py plot --torchrl runs/torchrl/trl_seed0 \
        --ours runs/torchrl/ours_seed0 --out docs/figures/torchrl_vs_ours.png

The learner is built from TorchRL's parts only: the env of
:mod:`resform.simulation.torchrl_env`, ``Collector`` (the former ``SyncDataCollector``),
``MultiAgentMLP`` (policy: shared parameters, decentralised; critic: shared, centralised
for MAPPO, decentralised for IPPO), ``NormalParamExtractor`` + ``TanhNormal`` (TorchRL's
multi-agent PPO recipe), ``GAE`` and ``ClipPPOLoss``. Set as close to our PPO
(``resform.learning.ppo``, Table I) as TorchRL allows: lr 3e-4 decaying linearly, gamma
0.99, lambda 0.95, clip 0.2 (also the value clip), 3 epochs, minibatches of ~1024
agent-steps (170 env-frames of 6 followers), 32 envs x 64 decisions = 12,288 agent-steps
per update, entropy 0.01, value weight 0.5, squared value loss, gradient-norm clip 0.5,
advantages normalised, staggered first episodes, the same flattened input as our flatten
encoder (o1, the masked neighbour buffer and its mask) normalised by the same running
normaliser (``RunningNorm``, updated once per batch), 2 x 256 ReLU layers. What differs
is listed in ``docs/torchrl.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
import warnings
from pathlib import Path

import torch
from torch import nn

from resform.learning.networks import RunningNorm
from resform.simulation.observation import OBS_NBR_DIM, OBS_SELF_DIM

G = "followers"
LOG_FIELDS = ["update", "steps", "wall_s", "samples_per_s", "formation_error",
              "episode_formation_error", "episode_return", "episodes", "loss_objective",
              "loss_critic", "loss_entropy", "entropy", "scale", "lr"]


class FlatObs(nn.Module):
    """Our flatten encoder's input, normalised as our networks do: ``[norm(o1),
    norm(o2) * mask (flattened), mask]`` ``[..., 10 + M * 7]``."""

    def __init__(self, n_max: int) -> None:
        super().__init__()
        self.norm_self = RunningNorm(OBS_SELF_DIM)
        self.norm_nbr = RunningNorm(OBS_NBR_DIM)
        self.out_dim = OBS_SELF_DIM + n_max * (OBS_NBR_DIM + 1)

    def update(self, self_obs: torch.Tensor, nbr: torch.Tensor, mask: torch.Tensor) -> None:
        self.norm_self.update(self_obs)
        self.norm_nbr.update(nbr, mask)

    def forward(self, self_obs: torch.Tensor, nbr: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        m = mask.to(nbr.dtype).unsqueeze(-1)
        nb = self.norm_nbr(nbr) * m
        return torch.cat([self.norm_self(self_obs), torch.cat([nb, m], -1).flatten(-2)], -1)


class CappedScale(nn.Module):
    """Our exploration schedule inside TorchRL's actor (``--scale capped``, a diagnostic):
    a state-independent scale ``exp(min(log_std, log cap))`` with ``log_std`` learned and
    ``cap`` falling linearly from 1/3 to ``std_final`` (set per update, as
    ``resform.learning.ppo.capped_log_std``). Maps the trunk's 4 outputs to (loc, scale)."""

    def __init__(self, dim: int = 4, init: float = 1.0 / 3.0) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.full((dim,), math.log(init)))
        self.register_buffer("log_cap", torch.tensor(math.log(init)))

    def forward(self, loc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        log_std = torch.minimum(self.log_std, self.log_cap)
        return loc, log_std.exp().expand_as(loc)


def build(n_agents: int, n_max: int, hidden: int, critic: str, scale: str = "state"):
    """The TorchRL actor (ProbabilisticActor) and critic (TensorDictSequential).

    ``scale``: ``"state"``, TorchRL's recipe (the trunk outputs loc and a state-dependent
    scale, ``NormalParamExtractor``); ``"capped"``, our schedule (:class:`CappedScale`)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from tensordict.nn.distributions import NormalParamExtractor
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

    flat = FlatObs(n_max)
    flat_mod = TensorDictModule(flat, in_keys=[(G, "self_obs"), (G, "nbr_obs"), (G, "nbr_mask")],
                                out_keys=[(G, "observation")])
    common = {"n_agent_inputs": flat.out_dim, "n_agents": n_agents, "share_params": True,
              "depth": 2, "num_cells": hidden, "activation_class": nn.ReLU}
    n_out, head = (8, NormalParamExtractor()) if scale == "state" else (4, CappedScale())
    policy_net = nn.Sequential(MultiAgentMLP(n_agent_outputs=n_out, centralised=False, **common),
                               head)
    policy_mod = TensorDictModule(policy_net, in_keys=[(G, "observation")],
                                  out_keys=[(G, "loc"), (G, "scale")])
    actor = ProbabilisticActor(
        TensorDictSequential(flat_mod, policy_mod), in_keys=[(G, "loc"), (G, "scale")],
        out_keys=[(G, "action")], distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0}, return_log_prob=True)
    value_net = MultiAgentMLP(n_agent_outputs=1, centralised=critic == "central", **common)
    value = TensorDictSequential(flat_mod, TensorDictModule(
        value_net, in_keys=[(G, "observation")], out_keys=[(G, "state_value")]))
    return actor, value, flat, policy_net


def _atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(args: argparse.Namespace) -> None:
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from resform.simulation.torchrl_env import make_env

    if args.threads:
        torch.set_num_threads(args.threads)
    # advantages normalised over the minibatch's agents too, as ours over its buffer: meant
    warnings.filterwarnings("ignore", message="You requested advantage normalization")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = out / "checkpoint.pt"
    ck = torch.load(ck_path, weights_only=False) if ck_path.exists() else None
    cfg = ck["config"] if ck else {
        "scenario": args.scenario, "seed": args.seed, "n_envs": args.n_envs,
        "horizon": args.horizon, "total_steps": args.total_steps, "critic": args.critic,
        "scale": args.scale, "std_final": 0.05, "stagger": not args.no_stagger,
        "hidden": 256, "lr": 3e-4, "gamma": 0.99, "lmbda": 0.95, "clip": 0.2, "epochs": 3,
        "batch_size": 1024, "entropy": 0.01, "value_coef": 0.5, "max_grad_norm": 0.5,
        "decision_period": 5, "sim": args.sim}
    torch.manual_seed(cfg["seed"] + (ck["update"] if ck else 0))
    env = make_env(cfg["scenario"], cfg["n_envs"], decision_period=cfg["decision_period"],
                   seed=cfg["seed"] + (1000 * ck["update"] if ck else 0), compiled=cfg["sim"],
                   stagger=cfg.get("stagger", True))
    F, M = env.n_followers, env.scenario.n_max
    actor, value, flat, policy_net = build(F, M, cfg["hidden"], cfg["critic"],
                                           cfg.get("scale", "state"))
    loss = ClipPPOLoss(actor, value, clip_epsilon=cfg["clip"], entropy_coeff=cfg["entropy"],
                       critic_coeff=cfg["value_coef"], loss_critic_type="l2",
                       clip_value=cfg["clip"], normalize_advantage=True)
    loss.set_keys(reward=(G, "reward"), action=(G, "action"), value=(G, "state_value"),
                  done=(G, "done"), terminated=(G, "terminated"),
                  sample_log_prob=(G, "action_log_prob"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg["gamma"], lmbda=cfg["lmbda"])
    gae = loss.value_estimator
    opt = torch.optim.Adam(loss.parameters(), lr=cfg["lr"])
    frames = cfg["n_envs"] * cfg["horizon"]
    per_update = frames * F
    n_updates = math.ceil(cfg["total_steps"] / per_update)
    update = 0
    if ck:
        loss.load_state_dict(ck["loss"])
        flat.load_state_dict(ck["flat"])
        opt.load_state_dict(ck["opt"])
        update = ck["update"]
        print(f"resumed at update {update} ({update * per_update} agent-steps); the envs "
              "re-spawn (staggered)")
    else:
        (out / "config.json").write_text(json.dumps(cfg, indent=2))

    def set_cap(u: int) -> None:  # fixed within an iteration: its rollout and its update
        if isinstance(policy_net[1], CappedScale):
            cap = 1.0 / 3.0 - (1.0 / 3.0 - cfg["std_final"]) * u / n_updates
            policy_net[1].log_cap.fill_(math.log(cap))

    set_cap(update)
    log_path = out / "train_log.csv"
    rows = []
    if log_path.exists():
        with log_path.open() as f:
            rows = [r for r in csv.DictReader(f) if int(r["update"]) <= update]
    with log_path.open("w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)
    wall0 = float(rows[-1]["wall_s"]) if rows else 0.0
    collector = Collector(env, actor, frames_per_batch=frames, total_frames=-1,
                          exploration_type=ExplorationType.RANDOM,
                          auto_register_policy_transforms=False)
    mb = max(1, cfg["batch_size"] // F)  # env-frames per minibatch (all agents together)
    ep_err = torch.zeros(cfg["n_envs"], F)
    ep_ret = torch.zeros(cfg["n_envs"], F)
    ep_n = torch.zeros(cfg["n_envs"])
    stop_at = args.stop_after
    t0 = t_last = time.perf_counter()
    steps0 = update * per_update
    for data in collector:
        if update >= n_updates:
            break
        t_collect = time.perf_counter()
        nxt = data["next"]
        # episode statistics (a decision's formation_error is its mean over its dp steps)
        done = nxt["done"].squeeze(-1)  # [B, T]
        err = nxt[G, "formation_error"].squeeze(-1)
        rew = nxt[G, "reward"].squeeze(-1)
        fin_err, fin_ret = [], []
        for t in range(done.shape[1]):
            ep_err += err[:, t]
            ep_ret += rew[:, t]
            ep_n += 1
            d = done[:, t]
            if bool(d.any()):
                fin_err.append((ep_err[d] / ep_n[d].unsqueeze(-1)).mean(-1))
                fin_ret.append(ep_ret[d].mean(-1))
                ep_err[d], ep_ret[d], ep_n[d] = 0.0, 0.0, 0.0
        # per-agent done keys for GAE and the loss (episodes end for all followers at once)
        for key in ("done", "terminated"):
            nxt.set((G, key), nxt[key].unsqueeze(-1).expand(*done.shape, F, 1))
        flat.update(data[G, "self_obs"], data[G, "nbr_obs"], data[G, "nbr_mask"])
        frac = update / n_updates
        lr = max(1e-10, cfg["lr"] * (1.0 - frac))
        for g in opt.param_groups:
            g["lr"] = lr
        with torch.no_grad():
            gae(data, params=loss.critic_network_params,
                target_params=loss.target_critic_network_params)
        flat_data = data.reshape(-1)
        stats = {k: [] for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy")}
        n = flat_data.shape[0]
        for _ in range(cfg["epochs"]):
            perm = torch.randperm(n)
            for s in range(0, n - mb + 1, mb):
                ld = loss(flat_data[perm[s:s + mb]])
                total = ld["loss_objective"] + ld["loss_critic"] + ld["loss_entropy"]
                opt.zero_grad(set_to_none=True)
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), cfg["max_grad_norm"])
                opt.step()
                for k in stats:
                    stats[k].append(float(ld[k].detach()))
        update += 1
        set_cap(update)
        collector.update_policy_weights_()
        wall = wall0 + time.perf_counter() - t0
        steps = update * per_update
        row = {"update": update, "steps": steps, "wall_s": round(wall, 2),
               "samples_per_s": round((steps - steps0) / max(time.perf_counter() - t0, 1e-9), 1),
               "formation_error": float(err.mean()),
               "episode_formation_error": float(torch.cat(fin_err).mean()) if fin_err else "",
               "episode_return": float(torch.cat(fin_ret).mean()) if fin_ret else "",
               "episodes": sum(len(x) for x in fin_err), "lr": lr,
               "scale": float(data[G, "scale"].mean()),
               **{k: sum(v) / len(v) if v else float("nan") for k, v in stats.items()}}
        with log_path.open("a", newline="") as f:
            csv.DictWriter(f, LOG_FIELDS).writerow(row)
        if not args.quiet:
            print(f"update {update}/{n_updates} steps {steps} e_f {row['formation_error']:.3f} "
                  f"ep_e_f {row['episode_formation_error']} scale {row['scale']:.3f} "
                  f"{row['samples_per_s']:.0f} steps/s (collect {t_collect - t_last:.1f} s, "
                  f"update {time.perf_counter() - t_collect:.1f} s)", flush=True)
        t_last = time.perf_counter()
        stopping = stop_at is not None and steps >= stop_at
        if update % args.checkpoint_every == 0 or stopping or update >= n_updates:
            _atomic_save({"config": cfg, "update": update, "loss": loss.state_dict(),
                          "flat": flat.state_dict(), "opt": opt.state_dict()}, ck_path)
        if stopping:
            break
    collector.shutdown()
    if update >= n_updates:
        _atomic_save({"config": cfg, "update": update, "policy": policy_net.state_dict(),
                      "flat": flat.state_dict()}, out / "final.pt")
        print(f"trained {update * per_update} agent-steps -> {out}")


class TorchRLController:
    """The trained TorchRL policy's deterministic action ``tanh(loc)`` (the mean of the
    Gaussian before the tanh squash, as our actor's ``tanh(mean)``), held for
    ``decision_period`` simulator steps: a controller for our ``run_episodes``."""

    def __init__(self, run: Path) -> None:
        state = torch.load(run / "final.pt", weights_only=False)
        cfg = state["config"]
        from resform.simulation.scenario import load_scenario

        scen = load_scenario(cfg["scenario"])
        _, _, self.flat, self.policy_net = build(scen.n_followers, scen.n_max, cfg["hidden"],
                                                 cfg["critic"], cfg.get("scale", "state"))
        self.flat.load_state_dict(state["flat"])
        self.policy_net.load_state_dict(state["policy"])
        self.period = cfg["decision_period"]
        self.name = "torchrl"
        self.reset()

    def reset(self) -> None:
        self._calls, self._held = 0, None

    @torch.no_grad()
    def __call__(self, meas, obs) -> torch.Tensor:
        if self._held is None or self._calls % self.period == 0:
            loc, _ = self.policy_net(self.flat(obs.self_obs, obs.nbr_obs, obs.nbr_mask))
            self._held = torch.tanh(loc)
        self._calls += 1
        return self._held


def evaluate(args: argparse.Namespace) -> None:
    from resform.evaluation.rollout import run_episodes
    from resform.learning.policies import load_policy_controller
    from resform.simulation.scenario import BUILTIN_MISSIONS, load_scenario

    results: dict[str, dict] = {}
    for mission in args.missions.split(",") if args.missions else BUILTIN_MISSIONS:
        scen = load_scenario(mission)
        ctrls = {}
        if args.torchrl:
            ctrls["torchrl"] = TorchRLController(Path(args.torchrl))
        if args.ours:
            ctrls["ours"] = load_policy_controller("ours", scen, args.ours)
        for name, c in ctrls.items():
            s = run_episodes(scen, c, name, args.episodes, args.seed).summary()
            results.setdefault(name, {})[mission] = {
                k: s[k] for k in ("formation_error", "collision_rate", "attacked_fraction",
                                  "formation_error_std_over_episodes")}
            print(f"{mission:18s} {name:8s} e_f {s['formation_error']:.3f} "
                  f"cr {s['collision_rate']:.4f}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"episodes": args.episodes, "seed": args.seed,
                                          "torchrl": args.torchrl, "ours": args.ours,
                                          "results": results}, indent=2))
    print(f"wrote {args.out}")


def _curve(path: Path, col: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    with path.open() as f:
        for r in csv.DictReader(f):
            if r.get(col) not in (None, "", "nan"):
                xs.append(float(r["steps"]))
                ys.append(float(r[col]))
    return xs, ys


def plot(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ours = args.ours.split(",")
    names = args.ours_labels.split(",") if args.ours_labels else [""] * len(ours)
    if len(names) != len(ours):
        raise SystemExit("plot: --ours-labels needs one label per --ours run")
    runs = [(f"ours (flatten PPO{', ' + n if n else ''})", Path(o) / "train_log.csv", f"C{i}")
            for i, (o, n) in enumerate(zip(ours, names, strict=True))]
    runs.append(("TorchRL " + args.label, Path(args.torchrl) / "train_log.csv", "C3"))
    for ax, col, ylab in ((axes[0], "episode_formation_error", "episode formation error (m)"),
                          (axes[1], "episode_return", "episode return")):
        for label, path, color in runs:
            x, y = _curve(path, col)
            ax.plot([v / 1e6 for v in x], y, color=color, label=label, lw=1.2)
        ax.set_xlabel("agent-steps (M)")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    axes[1].set_yscale("symlog", linthresh=0.1)
    axes[0].legend()
    fig.suptitle(f"planar 'train' scenario, seed {args.seed} each (one seed: no spread)")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--out", required=True)
    t.add_argument("--scenario", default="train")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--n-envs", type=int, default=32)
    t.add_argument("--horizon", type=int, default=64)
    t.add_argument("--total-steps", type=int, default=3_000_000)
    t.add_argument("--critic", choices=("central", "local"), default="central",
                   help="central: MAPPO; local: IPPO")
    t.add_argument("--scale", choices=("state", "capped"), default="state",
                   help="state: TorchRL's state-dependent scale; capped: our std schedule")
    t.add_argument("--no-stagger", action="store_true",
                   help="all envs in step (the paper's layout; ours' default since ee75aa3)")
    t.add_argument("--sim", default="auto", help="simulator step: auto | compiled | eager")
    t.add_argument("--stop-after", type=int, default=None,
                   help="stop (with a checkpoint) once this many agent-steps are done")
    t.add_argument("--checkpoint-every", type=int, default=10, help="updates")
    t.add_argument("--threads", type=int, default=0)
    t.add_argument("--quiet", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("--torchrl")
    e.add_argument("--ours")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--missions", default="", help="comma-separated (default: the seven)")
    e.add_argument("--out", required=True)
    p = sub.add_parser("plot")
    p.add_argument("--torchrl", required=True)
    p.add_argument("--ours", required=True, help="one or more resform runs, comma-separated")
    p.add_argument("--ours-labels", help="a label per --ours run, comma-separated")
    p.add_argument("--label", default="MAPPO")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    args = ap.parse_args()
    {"train": train, "eval": evaluate, "plot": plot}[args.cmd](args)


if __name__ == "__main__":
    main()
