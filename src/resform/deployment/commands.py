"""Command-line entries of the deployment package: ``export``, ``fly``, ``plot-flight`` and
``calibrate-rc``. ``resform.cli`` calls :func:`add_deployment_commands`; ``docs/flight.md``
is the user's guide."""

from __future__ import annotations

import argparse
import logging
import sys


def _cmd_export(args: argparse.Namespace) -> int:
    from resform.deployment.export import describe, export_onnx

    path = export_onnx(args.policy, args.out)
    print(f"exported {args.policy} -> {path} ({path.stat().st_size} bytes)")
    print(describe(path))
    return 0


def _load_config(args: argparse.Namespace):  # -> FlightConfig
    from dataclasses import replace

    from resform.deployment.flight_config import load_flight_config

    cfg = load_flight_config(args.config)
    if getattr(args, "policy", None):
        cfg = cfg.with_(policy=replace(cfg.policy, source=args.policy))
    return cfg


def _limit_torch_threads() -> None:
    """One torch thread when torch is there (an export on the fly); flying needs no torch."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def _cmd_fly(args: argparse.Namespace) -> int:
    from resform.deployment.flight import FlightRuntime

    _limit_torch_threads()
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = _load_config(args)
    rt = FlightRuntime(cfg, dry_run=args.dry_run, duration=args.duration, log_path=args.log,
                       install_signal_handlers=True,
                       read_stdin=not args.no_keys and sys.stdin is not None
                       and sys.stdin.isatty())
    duration = cfg.duration if args.duration is None else args.duration
    print(f"flight '{cfg.name}': {cfg.n_drones} drones, {duration:g} s mission"
          f"{' (DRY RUN: nothing is sent to the drones)' if args.dry_run else ''}; "
          f"log {rt.log_path}", file=sys.stderr)
    res = rt.run()
    for name, fe in res.formation_error.items():
        print(f"  {name}: formation error mean {fe['mean']:.3f} m, max {fe['max']:.3f} m")
    for ev in res.events:
        if ev.action != "none":
            print(f"  safety: {ev.kind} {ev.drone or 'all'} -> {ev.action} {ev.detail}")
    print(f"flight ended: {res.reason} ({res.ticks} ticks, {res.overruns} overruns, mission "
          f"{res.mission_time:.1f} s) -> {res.log_path}")
    return 0 if res.reason == "completed" else 1


def _cmd_plot_flight(args: argparse.Namespace) -> int:
    from resform.deployment.flight_log import plot_flight, read_flight_log

    log = read_flight_log(args.log)
    out = plot_flight(log, args.out, title=args.title)
    print(f"{args.log}: {len(log.t)} ticks, {len(log.events)} events"
          f"{' (truncated)' if log.truncated else ''} -> {out}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from resform.deployment.calibration import calibrate_rc

    _limit_torch_threads()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    cfg = _load_config(args)
    try:
        steps = [int(v) for v in args.rc.split(",")]
    except ValueError:
        raise ValueError(f"--rc: comma-separated integers in 1..100, got {args.rc!r}") from None
    res = calibrate_rc(cfg, args.drone, steps, step_s=args.step_s, axis=args.axis)
    for rc, speed in res.samples:
        print(f"  rc {rc:4d}: {speed:.3f} m/s")
    print(f"{args.drone} {args.axis}: {res.gain:.1f} rc units per m/s (fit residual "
          f"{res.residual:.3f} m/s) -> set rc_gain = {res.gain:.1f} in [[drones]] "
          f"name = \"{args.drone}\"")
    return 0


def add_deployment_commands(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser("export", help="export a policy's mean action to one ONNX file")
    e.add_argument("--policy", required=True,
                   help="shipped name (gat | ppo | sac | gat-dr | gat-relay), policy directory or "
                   "training run")
    e.add_argument("--out", required=True, help="output .onnx path")
    e.set_defaults(func=_cmd_export)

    f = sub.add_parser("fly", help="fly a formation (Tellos + motion capture); docs/flight.md")
    f.add_argument("--config", required=True,
                   help="flight TOML file or shipped name (paper_flight)")
    f.add_argument("--dry-run", action="store_true",
                   help="run poses, observations, policy and safety; send nothing to drones")
    f.add_argument("--duration", type=float, help="mission seconds (overrides mission.duration)")
    f.add_argument("--policy", help="override policy.source (shipped name, directory, .onnx, "
                   "or a learning-free law: relay-judge | relay-reach | relay-keep | relay-ahead | "
                   "relay-sensed | relay-reference | relay-displacement | pred-displacement | "
                   "displacement)")
    f.add_argument("--log", help="log path (default: the config's log pattern)")
    f.add_argument("--no-keys", action="store_true",
                   help="do not read 'l'/'e' + Enter from the terminal")
    f.add_argument("--quiet", action="store_true", help="log warnings only")
    f.set_defaults(func=_cmd_fly)

    p = sub.add_parser("plot-flight", help="the Sim2Real figure of a flight log")
    p.add_argument("log", help="flight log (.jsonl) written by 'resform fly'")
    p.add_argument("--out", required=True, help="output image (.png, .pdf, .svg)")
    p.add_argument("--title", help="figure title")
    p.set_defaults(func=_cmd_plot_flight)

    c = sub.add_parser("calibrate-rc",
                       help="measure one Tello's m/s per rc unit with the motion capture")
    c.add_argument("--config", required=True, help="flight TOML (drones, mocap, limits)")
    c.add_argument("--drone", required=True, help="name of the drone to calibrate")
    c.add_argument("--rc", default="20,35,50", help="rc step values to fly (comma list)")
    c.add_argument("--step-s", type=float, default=1.5, help="seconds per step (each way)")
    c.add_argument("--axis", choices=("forward", "left", "up"), default="forward")
    c.set_defaults(func=_cmd_calibrate)
