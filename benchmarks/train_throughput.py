"""PPO training throughput: rollout and update samples/s, and the wall time of a 3 M-step run.

Trains PPO with the shipped GAT recipe (``resform.learning.retrain.shipped_configs``: the
link estimator, its auxiliary loss, the std cap; the rollout layout and the simulator of
the config's defaults) for a slice of ``--steps`` agent-steps and reports, separately:

* the first iteration (it includes compiling the simulator step for the batch size);
* the rollout (``Trainer.collect``) and the update (``Trainer.update_policy``) of the
  other iterations, each with its agent-steps per second (the update's samples/s counts
  each buffer sample once, as the rollout's does; ``epochs`` passes are inside it);
* the minutes a 3 M-step run takes: the first iteration plus the steady iterations at
  the measured rate (no logging or checkpoint I/O).

    python benchmarks/train_throughput.py [--steps 245760] [--encoder gat] [--threads 2]
                                          [--set KEY=VALUE ...] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import torch

from resform.learning.ppo import build_trainer
from resform.learning.retrain import shipped_configs


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=245_760, help="agent-steps in the slice")
    ap.add_argument("--encoder", default="gat")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config field (e.g. sim=eager, n_envs=16, horizon=128)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    changes = dict(k.split("=", 1) for k in args.set)
    cfg = shipped_configs()["gat"].replace(encoder=args.encoder, total_steps=3_000_000,
                                          **{k: _value(v) for k, v in changes.items()})
    tr = build_trainer(cfg)
    t0 = time.perf_counter()
    tr.update_policy(tr.collect())
    tr.update += 1
    first = time.perf_counter() - t0
    t_roll = t_upd = 0.0
    n = 0
    while tr.steps_done < args.steps or n == 0:
        a = time.perf_counter()
        buf = tr.collect()
        b = time.perf_counter()
        tr.update_policy(buf)
        tr.update += 1
        t_roll += b - a
        t_upd += time.perf_counter() - b
        n += 1
    size = tr.update_size
    roll_sps, upd_sps = n * size / t_roll, n * size / t_upd
    minutes = (first + (math.ceil(3_000_000 / size) - 1) * (t_roll + t_upd) / n) / 60
    sps = 3_000_000 / (minutes * 60)
    print(f"PPO-{args.encoder}: n_envs {cfg.n_envs} x horizon {cfg.horizon} "
          f"({size} agent-steps per update), sim {tr.step_fn.mode}, threads "
          f"{torch.get_num_threads()}, load {os.getloadavg()[0]:.2f}")
    print(f"first iteration (compiles the simulator): {first:.1f} s")
    print(f"rollout: {roll_sps:,.0f} samples/s ({t_roll / n:.3f} s per update)")
    print(f"update:  {upd_sps:,.0f} samples/s ({t_upd / n:.3f} s per update, "
          f"{cfg.epochs} epochs of {cfg.batch_size}-sample minibatches)")
    print(f"samples/s over a 3M-step run: {sps:,.0f}")
    print(f"minutes for 3M steps (extrapolated): {minutes:.2f}")
    if n * size < 200_000:
        print("warning: slice < 200k steps, the extrapolation is rough", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"samples_per_s": sps, "minutes_for_3m_steps": minutes,
                       "rollout_samples_per_s": roll_sps, "update_samples_per_s": upd_sps,
                       "first_iteration_s": first, "steps_measured": n * size,
                       "n_envs": cfg.n_envs, "horizon": cfg.horizon, "sim": tr.step_fn.mode,
                       "threads": torch.get_num_threads()}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
