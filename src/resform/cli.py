"""The ``resform`` command line. Every command is documented in ``docs/cli.md``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from resform.allocator import tune_malloc
from resform.simulation.scenario import BUILTIN_MISSIONS, ScenarioError


def _cmd_eval(args: argparse.Namespace) -> int:
    from resform.evaluation.controllers import make_controller
    from resform.evaluation.rollout import run_episodes
    from resform.simulation.scenario import load_scenario

    scen = load_scenario(args.mission or args.scenario)
    ctrl = make_controller(args.controller, scen, args.policy)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)  # an unusable --out fails before the rollout
    t0 = time.perf_counter()
    roll = run_episodes(scen, ctrl, args.controller, episodes=args.episodes, seed=args.seed,
                        progress=not args.quiet)
    summ = roll.summary()
    summ["wall_s"] = round(time.perf_counter() - t0, 3)
    (out / "results.json").write_text(json.dumps(summ, indent=1))
    if args.figures:
        from resform.evaluation import figures

        figures.plot_error_over_time({args.controller: roll}, out / "formation_error.png",
                                     f"{args.controller} on {scen.name}")
        figures.plot_trajectories_3d(roll, out / "trajectories.png",
                                     f"{args.controller} on {scen.name}")
        figures.animate_episode(roll, out / "replay.gif")
    print(f"{args.controller} on {scen.name}: formation_error {summ['formation_error']:.4f} m, "
          f"collision_rate {summ['collision_rate']:.4f}, attacked_fraction "
          f"{summ['attacked_fraction']:.3f} ({summ['episodes']} episodes) -> {out}/results.json")
    return 0


def _cmd_table(args: argparse.Namespace) -> int:
    from resform.evaluation.controllers import available_controllers, check_controllers
    from resform.evaluation.table import evaluate_grid, write_figures, write_table
    from resform.simulation.scenario import load_scenario

    controllers = args.controllers.split(",") if args.controllers else available_controllers()
    missions = args.missions.split(",") if args.missions else list(BUILTIN_MISSIONS)
    scenarios = [load_scenario(m) for m in missions]  # every name checked before any run
    check_controllers(controllers, scenarios[0])
    t0 = time.perf_counter()
    from resform.ray_support import ray_session  # imports Ray only with --ray

    with ray_session(args.ray):
        rollouts = evaluate_grid(controllers, missions, args.episodes, args.seed,
                                 progress=not args.quiet, ray=args.ray is not None)
    out = Path(args.out)
    md = write_table(rollouts, out)
    if not args.no_figures:
        made = write_figures(rollouts, out / "figures", animate=not args.no_animation)
        print(f"{len(made)} figures in {out / 'figures'}")
    print(md)
    print(f"table written to {out}/table.md, table.csv, table.json "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def _parse_set(pairs: list[str] | None) -> dict:
    """``--set key=value`` pairs; values parsed as JSON when possible (numbers, bools)."""
    out: dict = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        try:
            out[k.strip().replace("-", "_")] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip().replace("-", "_")] = v
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from resform.learning.config import CONFIGS, config_from_dict, config_help

    cls = CONFIGS[args.algo or "ppo"]
    if args.help_config:
        for name, text in config_help(cls).items():
            print(f"  {name:18s} {text} (default: {getattr(cls(), name)!r})")
        return 0
    if args.resume:  # the run's config.json says which trainer and how
        from resform.learning.train import resume_run

        fixed = [f"--{k}" for k in ("algo", "set", "encoder", "seed", "scenario")
                 if getattr(args, k) not in (None, [])]
        if fixed:
            print(f"resform train --resume: {', '.join(fixed)} would change the run's saved "
                  "config (only --steps may; the run's config.json names its algo)",
                  file=sys.stderr)
            return 2

        out = Path(args.resume)
        tr = resume_run(out, total_steps=args.steps, stop_after=args.stop_after,
                        progress=not args.quiet)
    else:
        if not args.out:
            print("resform train: --out DIR is required (or --resume DIR)", file=sys.stderr)
            return 2
        out = Path(args.out)
        d = {k: v for k, v in (("encoder", args.encoder), ("seed", args.seed),
                               ("total_steps", args.steps), ("scenario", args.scenario))
             if v is not None}
        d.update(_parse_set(args.set))
        cfg = config_from_dict(cls, d)  # every field checked before any work starts
        from resform.learning.train import train

        tr = train(cfg, out, stop_after=args.stop_after, progress=not args.quiet)
    print(f"trained {tr.steps_done} agent-steps -> {out} (config.json, train_log.csv, "
          f"checkpoints/, final/)")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from resform.learning import sweep

    base = {k: v for k, v in (("encoder", args.encoder), ("total_steps", args.steps))
            if v is not None}
    base.update(_parse_set(args.set))
    trials = sweep.plan_trials(args.out, args.algo, base, sweep.parse_seeds(args.seeds),
                               sweep.parse_grid(args.grid))
    sweep.preflight(trials)  # every trial checked before any work starts
    rows = sweep.run_sweep(args.out, trials, ray_address=args.ray, progress=not args.quiet)
    for r in rows:
        fte = r["final_training_error"]
        print(f"{r['status']:8s} {'-' if fte is None else f'{fte:.4f}':>8s}  {r['trial']}")
    rc, problems = sweep.sweep_exit_code(rows)
    for p in problems:
        print(f"resform sweep: {p}", file=sys.stderr)
    print(f"{sum(r['status'] == 'done' for r in rows)}/{len(rows)} trials done -> "
          f"{Path(args.out) / 'summary.json'}")
    return rc


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from resform.evaluation.reproduce import reproduce

    out = Path(args.out)
    policy_dirs = None
    if args.train:
        from resform.learning.retrain import retrain_all

        policy_dirs = retrain_all(out / "train", seeds=args.seeds, progress=not args.quiet)
    from resform.ray_support import ray_session  # imports Ray only with --ray

    with ray_session(args.ray):
        md = reproduce(out, args.episodes, args.seed, progress=not args.quiet,
                       policy_dirs=policy_dirs, ray=args.ray is not None)
    print(md)
    print(f"written to {out}: table.md, table.csv, table.json, targets.txt, figures/")
    return 0


def _cmd_robustness(args: argparse.Namespace) -> int:
    from resform.evaluation.controllers import available_controllers, check_controllers
    from resform.evaluation.robustness import BASE_MISSION, robustness
    from resform.simulation.scenario import load_scenario

    controllers = (args.controllers.split(",") if args.controllers
                   else available_controllers(general=True))
    policy_dirs = {}
    for pair in args.policy or []:
        name, sep, folder = pair.partition("=")
        if not sep or not name or not folder:
            print(f"resform robustness: --policy expects NAME=DIR, got {pair!r}",
                  file=sys.stderr)
            return 2
        if not Path(folder).exists():
            print(f"resform robustness: --policy {name}: no such directory {folder}",
                  file=sys.stderr)
            return 2
        policy_dirs[name] = folder
        if name not in controllers:
            controllers.append(name)
    axes = args.axes.split(",") if args.axes else None
    if args.workers is not None and args.workers < 1:
        print("resform robustness: --workers must be >= 1", file=sys.stderr)
        return 2
    check_controllers(controllers, load_scenario(BASE_MISSION), policy_dirs)  # before any run
    t0 = time.perf_counter()
    from resform.ray_support import ray_session  # imports Ray only with --ray

    command = "resform robustness " + " ".join(sys.argv[2:]) if sys.argv[1:2] == [
        "robustness"] else "resform robustness"
    with ray_session(args.ray):
        rows = robustness(Path(args.out), controllers, axes, quick=args.quick,
                          episodes=args.episodes, seed=args.seed, workers=args.workers,
                          ray=args.ray is not None, figures=not args.no_figures,
                          progress=not args.quiet, command=command,
                          policy_dirs=policy_dirs)
    report = (Path(args.out) / "robustness.md").read_text()
    print("## " + report.split("\n## ")[1])  # the headline table
    print(f"{len(rows)} rows -> {args.out}/robustness.json, robustness.md, figures/ "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


def _cmd_train_estimator(args: argparse.Namespace) -> int:
    from resform.learning.estimator import estimator_config, train_estimator

    d = {k: v for k, v in (("encoder", args.encoder), ("seed", args.seed),
                           ("scenario", args.scenario)) if v is not None}
    d.update(_parse_set(args.set))
    cfg = estimator_config(d)  # every field checked before any work starts
    meta = train_estimator(cfg, Path(args.out), progress=not args.quiet)
    held = meta["holdout_loss"]
    print(f"link estimator ({cfg.encoder}, {meta['samples']} samples): training loss "
          f"{meta['train_loss'][-1]:.4f}, held-out {'-' if held is None else f'{held:.4f}'} "
          f"-> {args.out}/estimator.safetensors; use it with --controller est-displacement "
          f"--policy {args.out}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    import dataclasses

    from resform.evaluation.compare import Protocol, quick_protocol, run_compare
    from resform.learning import sweep

    proto = quick_protocol() if args.quick else Protocol()
    changes: dict = {}
    if args.seeds:
        changes["seeds"] = tuple(sweep.parse_seeds(args.seeds))
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.variants:
        changes["variants"] = tuple(args.variants.split(","))
    if args.episodes is not None:
        changes["episodes"] = args.episodes
    if args.grid:
        changes["grids"] = {**proto.grids, "ppo": sweep.parse_grid(args.grid)}
    proto = dataclasses.replace(proto, **changes)
    report = run_compare(Path(args.out), proto, ray_address=args.ray,
                         progress=not args.quiet, train=not args.no_train,
                         merge=args.merge or ())
    print((Path(args.out) / "compare.md").read_text())
    print(f"{len(report['variants'])} variants -> {args.out}/compare.json, compare.md, "
          f"figures/ ({report['wall_s']:.0f} s)"
          + ("" if report["complete"] else "; partial: not every trial is trained"))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="resform", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("eval", help="evaluate one controller on one mission or scenario file")
    e.add_argument("--controller", required=True,
                   help="distance | displacement | angle | nbr-displacement | "
                   "pred-displacement | relay-displacement | relay-reference | relay-sensed | "
                   "relay-ahead | relay-keep | relay-reach | relay-judge | est-displacement | "
                   "ppo | sac | gat | gat-dr | gat-relay")
    g = e.add_mutually_exclusive_group(required=True)
    g.add_argument("--mission", choices=BUILTIN_MISSIONS, help="a built-in mission")
    g.add_argument("--scenario", help="a scenario TOML file")
    e.add_argument("--policy", help="a training run directory (for a learned controller) or "
                   "an estimator directory (est-displacement)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", required=True, help="output directory (results.json)")
    e.add_argument("--figures", action="store_true", help="also write figures and a replay GIF")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_cmd_eval)

    t = sub.add_parser("table", help="every controller on the seven missions (paper Table II)")
    t.add_argument("--out", required=True)
    t.add_argument("--episodes", type=int, default=10)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--controllers", help="comma-separated subset (default: all available)")
    t.add_argument("--missions", help="comma-separated subset (default: the seven)")
    t.add_argument("--no-figures", action="store_true")
    t.add_argument("--no-animation", action="store_true")
    t.add_argument("--quiet", action="store_true")
    t.add_argument("--ray", metavar="ADDRESS|local", help="spread the (controller, mission) "
                   "runs over Ray (local: a local instance); results identical to a local run")
    t.set_defaults(func=_cmd_table)

    r = sub.add_parser("reproduce", help="the main job: the paper's whole table and figures")
    r.add_argument("--out", default="out/reproduce")
    r.add_argument("--episodes", type=int, default=10)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--train", action="store_true",
                   help="retrain GAT-PPO, flatten-PPO and SAC first (3 seeds each)")
    r.add_argument("--seeds", type=int, default=3, help="training seeds with --train")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--ray", metavar="ADDRESS|local", help="spread the (controller, mission) "
                   "runs over Ray (local: a local instance); results identical to a local run")
    r.set_defaults(func=_cmd_reproduce)

    rb = sub.add_parser("robustness", help="every controller over the robustness matrix: "
                        "swarms, attack models, noise, delay, speed, dynamics")
    rb.add_argument("--out", required=True, help="output directory (robustness.json, "
                    "robustness.md, figures/)")
    rb.add_argument("--quick", action="store_true",
                    help="one or two values per axis, 4 episodes of 10 s (CI; about 80 s)")
    rb.add_argument("--controllers", help="comma-separated subset (default: all available)")
    rb.add_argument("--axes", help="comma-separated subset of the axes (default: all; "
                    "docs/robustness.md lists them)")
    rb.add_argument("--policy", action="append", metavar="NAME=DIR",
                    help="also evaluate your own policy (a training run, or an estimator "
                    "directory for NAME est-displacement) under NAME; repeatable")
    rb.add_argument("--episodes", type=int, help="episodes per cell (default 10; 4 with --quick)")
    rb.add_argument("--seed", type=int, default=0, help="evaluation seed (spawns)")
    rb.add_argument("--workers", type=int, help="local worker processes (default: CPU count)")
    rb.add_argument("--no-figures", action="store_true")
    rb.add_argument("--quiet", action="store_true")
    rb.add_argument("--ray", metavar="ADDRESS|local", help="spread the (controller, cell) runs "
                    "over Ray (local: a local instance); results identical to a local run")
    rb.set_defaults(func=_cmd_robustness)

    tr = sub.add_parser("train", help="train a follower policy (PPO or SAC)")
    tr.add_argument("--algo", choices=("ppo", "sac"),
                    help="the trainer of a new run (default ppo; a resumed run keeps its own)")
    tr.add_argument("--encoder", help="neighbour encoder: gat (default for ppo), gat-sigmoid, "
                    "entity, flatten (default for sac; alias mlp)")
    tr.add_argument("--steps", type=int, help="agent-steps (default 3,000,000)")
    tr.add_argument("--seed", type=int)
    tr.add_argument("--scenario",
                    help="training scenario name or TOML file (default: train-tilt30)")
    tr.add_argument("--out", help="run directory (must not hold a run already)")
    tr.add_argument("--resume", metavar="DIR", help="continue the run in DIR exactly")
    tr.add_argument("--stop-after", type=int, metavar="N",
                    help="stop with a checkpoint after N agent-steps (resumable)")
    tr.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override any config field (see --help-config)")
    tr.add_argument("--help-config", action="store_true", help="list the config fields")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_cmd_train)

    cp = sub.add_parser("compare", help="the comparison protocol: every variant trained alike, "
                        "selected on the validation set, judged on the missions and cells")
    cp.add_argument("--out", required=True, help="directory (one sweep per variant, "
                    "compare.json, compare.md, figures/); rerun to resume")
    cp.add_argument("--quick", action="store_true",
                    help="a tiny run of the whole machinery (CI; its numbers mean nothing)")
    cp.add_argument("--variants", help="comma-separated subset of the variants")
    cp.add_argument("--seeds", help="training seeds (default 0,1,2,3,4)")
    cp.add_argument("--steps", type=int, help="agent-steps per trial (default 3,000,000)")
    cp.add_argument("--episodes", type=int, help="evaluation episodes per scenario (default 10)")
    cp.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="replace the PPO variants' tuning grid (repeatable; default "
                    "compare.GRIDS['ppo']; the report records the grid used)")
    cp.add_argument("--no-train", action="store_true",
                    help="train nothing: select and report on the trials already trained "
                    "(a partial report says so)")
    cp.add_argument("--ray", metavar="ADDRESS|local", help="train the trials on Ray Tune")
    cp.add_argument("--merge", action="append", metavar="COMPARE_JSON",
                    help="an earlier compare.json whose other variants join the report "
                    "(its budget, scenarios, episodes and grids must match; repeatable)")
    cp.add_argument("--quiet", action="store_true")
    cp.set_defaults(func=_cmd_compare)

    te = sub.add_parser("train-estimator", help="fit the link estimator of est-displacement "
                        "by supervised regression (no RL)")
    te.add_argument("--out", required=True, help="directory (estimator.safetensors, meta.json)")
    te.add_argument("--encoder", help="gat (default) | entity | flatten")
    te.add_argument("--seed", type=int)
    te.add_argument("--scenario", help="training scenario (default train-tilt30)")
    te.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a field of resform.learning.estimator.EstimatorConfig")
    te.add_argument("--quiet", action="store_true")
    te.set_defaults(func=_cmd_train_estimator)

    sw = sub.add_parser("sweep", help="train every seed x grid point (resumable; Ray)")
    sw.add_argument("--out", required=True, help="sweep directory (trials/, summary.json)")
    sw.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    sw.add_argument("--encoder", help="neighbour encoder (default: the algo's)")
    sw.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    sw.add_argument("--steps", type=int, help="agent-steps per trial (default 3,000,000)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="override a config field in every trial (as for train)")
    sw.add_argument("--grid", action="append", metavar="KEY=V1,V2",
                    help="vary a config field: one trial per value (and per seed)")
    sw.add_argument("--ray", metavar="ADDRESS|local",
                    help="run the trials as Ray Tune trials (local: a local instance)")
    sw.add_argument("--quiet", action="store_true")
    sw.set_defaults(func=_cmd_sweep)

    from resform.deployment.commands import add_deployment_commands

    add_deployment_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    tune_malloc()  # every command steps the simulator or trains: see resform.allocator
    episodes = getattr(args, "episodes", None)  # None: the command's own default
    if episodes is not None and episodes < 1:
        print("resform: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"resform: {exc}", file=sys.stderr)
        return 2
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        print(f"resform: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # CheckpointError and friends
        print(f"resform: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a path that is a file, a directory without write permission, ...
        print(f"resform: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
