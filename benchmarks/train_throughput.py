"""PPO training throughput: samples/s and the wall time of a full 3 M-step run.

Trains PPO (default encoder GAT, the shipped configuration) for a slice of ``--steps``
agent-steps (at least 200 k for the extrapolation to count) and reports samples/s over
the whole slice (rollouts + updates; no logging or checkpoint I/O),
the split between rollout and update, and the extrapolated minutes for 3 M steps.

    python benchmarks/train_throughput.py [--steps 245760] [--encoder gat] [--threads 2]
                                          [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

from resform.learning.ppo import build_trainer
from resform.learning.retrain import shipped_configs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=245_760, help="agent-steps in the slice")
    ap.add_argument("--encoder", default="gat")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--json", help="write {samples_per_s, minutes_for_3m_steps} here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = shipped_configs()["gat"].replace(encoder=args.encoder, total_steps=3_000_000)
    tr = build_trainer(cfg)
    t_roll = t_upd = 0.0
    t0 = time.perf_counter()
    while tr.steps_done < args.steps:
        a = time.perf_counter()
        buf = tr.collect()
        b = time.perf_counter()
        tr.update_policy(buf)
        tr.update += 1
        t_roll += b - a
        t_upd += time.perf_counter() - b
    wall = time.perf_counter() - t0
    sps = tr.steps_done / wall
    minutes = 3_000_000 / sps / 60
    print(f"PPO-{args.encoder}: {tr.steps_done} agent-steps in {wall:.1f} s "
          f"(rollout {t_roll:.1f} s, update {t_upd:.1f} s), threads {torch.get_num_threads()}, "
          f"load {os.getloadavg()[0]:.2f}")
    print(f"samples/s: {sps:,.0f}")
    print(f"minutes for 3M steps (extrapolated): {minutes:.2f}")
    if tr.steps_done < 200_000:
        print("warning: slice < 200k steps, the extrapolation is rough", file=sys.stderr)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"samples_per_s": sps, "minutes_for_3m_steps": minutes,
                       "steps_measured": tr.steps_done, "threads": torch.get_num_threads()},
                      fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
