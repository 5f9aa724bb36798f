"""Flight runtime latency: pose in -> commands out for one control tick, five drones.

Runs the real :class:`resform.deployment.flight.FlightRuntime` tick (dry run, mission
phase, the paper's five-drone config) on poses of the formation moving along its path
(2 mm noise), built outside the timed path as NatNet's receiver thread builds them: pose
read, staleness and safety checks
(poses, geofence), velocity estimate, the leader law, the followers' observation with the
training code (``under_attack`` + ``measure`` + ``policy_observation``, on NumPy arrays,
batch 1), the ONNX policy (onnxruntime, one thread), limits, heading hold and the body-frame
conversion that is logged. No network (dry run: nothing is sent); the log write after the
commands is timed separately. torch is not imported (the runtime does not need it).

Reported: p50 / p99 of the tick's compute (``FlightRuntime.tick_compute_s``: from reading
the poses to the commands being ready), of the whole tick including the log record, and
the share of the observation code and of onnxruntime (timed in isolation on the same
inputs).

    python benchmarks/flight_latency.py [--ticks 5000]
        [--policy gat|PATH.onnx|relay-reference|sep-relay-reach|...] [--law-latency S]
        [--json FILE]

``--policy`` is loaded as ``resform fly`` loads ``policy.source``. ``--law-latency``:
``control.law_latency`` (s), which the predicting laws (``relay-ahead``, ...) predict that
many control ticks ahead (``resform.control.laws.predict_ahead``) and ``sep-<name>``'s push
takes as its lead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _pct(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--policy", default=None,
                    help="shipped name, policy/run directory, .onnx or a learning-free law "
                         "(relay-reference, ...; default: gat if shipped, else a linear "
                         "test policy)")
    ap.add_argument("--law-latency", type=float, default=0.0,
                    help="control.law_latency (s): the predicting laws' and sep-<name>'s lead "
                         "(default 0)")
    ap.add_argument("--json", help="write {p50_ms, p99_ms, ...} here")
    args = ap.parse_args(argv)

    from resform.deployment.flight import FlightRuntime
    from resform.deployment.flight_config import load_flight_config
    from resform.deployment.flight_log import FlightLogWriter
    from resform.deployment.policy import LawPolicy, OnnxPolicy, load_flight_policy
    from resform.deployment.pose import Pose, PoseSource
    from resform.deployment.safety import DroneStatus
    from resform.learning.locate import shipped_policy_names

    tmp = Path(tempfile.mkdtemp(prefix="flight_latency_"))
    source = args.policy
    if source is None:
        source = "gat" if "gat" in shipped_policy_names() else None
    if source is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from test_flight import _simple_policy_onnx

        onnx_path = _simple_policy_onnx(tmp / "linear.onnx")
        source = "linear test policy"
    cfg = load_flight_config("paper_flight")
    if source == "linear test policy":
        policy = OnnxPolicy(onnx_path, threads=1, law_tau=cfg.control.law_tau)
    else:  # what `resform fly` loads for policy.source (a law, sep-<name>, an ONNX)
        cfg = cfg.with_(policy=replace(cfg.policy, source=source),
                        control=replace(cfg.control, law_latency=args.law_latency))
        policy = load_flight_policy(cfg)
    base = np.array([0.0, -1.5, 1.0]) + np.asarray(cfg.offsets_all)
    rng = np.random.default_rng(0)
    t0 = time.monotonic()

    def provider(i: int):
        def pose() -> tuple[float, float, float, float]:
            t = time.monotonic() - t0
            p = base[i] + [0.0, 1.0 - math.cos(2 * math.pi * t / 8.0), 0.0]
            p = p + rng.normal(0.0, 0.002, 3)
            return (*p, 0.1 * i)
        return pose

    class BenchSource(PoseSource):
        """Like NatNetPoseSource: poses are built off the control thread (here: by
        ``advance()``, outside the timing); ``latest()`` copies the table."""

        def __init__(self) -> None:
            self.names = [d.rigid_body for d in cfg.drones]
            self._poses: dict[str, Pose] = {}
            self.advance()

        def advance(self) -> None:
            now = time.monotonic()
            self._poses = {nm: Pose.from_yaw(nm, p[:3], p[3], now) for nm, p in
                           ((nm, np.array(provider(i)())) for i, nm in enumerate(self.names))}

        def start(self) -> None:
            pass

        def stop(self) -> None:
            pass

        def latest(self) -> dict[str, Pose]:
            return dict(self._poses)

    src = BenchSource()
    rt = FlightRuntime(cfg, dry_run=True, pose_source=src, policy=policy,
                       log_path=tmp / "bench.jsonl")
    rt._log = FlightLogWriter(rt.log_path)
    rt._connect()
    src.advance()
    rt._preflight()
    for i in range(rt.n):
        rt.safety.set_status(i, DroneStatus.FLYING)
    rt._enter_hover()
    rt._enter_mission()
    rt.reference.origin = base[0].copy()

    compute, whole = [], []
    for k in range(args.warmup + args.ticks):
        src.advance()
        start = time.perf_counter()
        rt._tick("mission", time.monotonic())
        end = time.perf_counter()
        if k >= args.warmup:
            compute.append(rt.tick_compute_s)
            whole.append(end - start)
        if rt.mission_time > cfg.duration:  # keep the reference inside its table
            rt.mission_time = 0.0

    # the parts, in isolation, on the last tick's inputs
    ctl = rt.controller
    pos, vel, usable = rt.pos.copy(), rt.estimator.vel.copy(), rt.usable.copy()
    z = np.zeros(3)
    from resform.simulation.observation import measure, policy_observation, under_attack

    def observation():  # -> the measurements
        p = pos.astype(np.float32)[None]
        v = vel.astype(np.float32)[None]
        up = ~under_attack(p[:, 1:], ctl.att_pos, ctl.att_range, ctl.att_targets)
        m = measure(p, v, np.zeros((1, 3), np.float32), up, ctl.offsets_all, cfg.comm_range,
                    ctl.n_meas, self_mask=ctl.self_mask)
        policy_observation(m, dual_mode=True)
        return m

    out = ctl.step(pos, vel, usable, pos[0], z, z)
    meas = observation()
    decide = (("law", lambda: policy.velocity_command(meas)) if isinstance(policy, LawPolicy)
              else ("onnx", lambda: policy(out.self_obs, out.nbr_obs, out.nbr_mask)))
    parts = {}
    for name, fn in (("observation", observation), decide):
        ts = []
        for _ in range(args.warmup):
            fn()
        for _ in range(min(args.ticks, 3000)):
            s = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - s)
        parts[name] = _pct(ts)
    rt._log.close()
    src.stop()

    res = {**_pct(compute), "with_log": _pct(whole), "parts": parts,
           "share_of_p50": {k: v["p50_ms"] / _pct(compute)["p50_ms"] for k, v in parts.items()},
           "ticks": args.ticks, "drones": rt.n, "policy": source,
           "n_max": policy.n_max, "torch_imported": "torch" in sys.modules,
           "onnx_threads": 1, "overrun_budget_ms": 1e3 / cfg.control.control_hz,
           "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}
    print(f"pose -> commands, {rt.n} drones, {args.ticks} ticks, policy {source}: "
          f"p50 {res['p50_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms "
          f"(with the log record: p50 {res['with_log']['p50_ms']:.3f} ms, "
          f"p99 {res['with_log']['p99_ms']:.3f} ms)")
    for k, v in parts.items():
        print(f"  {k}: p50 {v['p50_ms']:.3f} ms, p99 {v['p99_ms']:.3f} ms "
              f"({100 * res['share_of_p50'][k]:.0f}% of the tick's p50)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
