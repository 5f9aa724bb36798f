"""Compiled ``observation.measure`` per neighbour-selection method, at a few swarm sizes.

``measure`` (neighbour selection and the gathers of each neighbour's position, velocity
and slot offset) is the largest part of the compiled simulator step. This prints, for
each method of :func:`~resform.simulation.observation.select_nearest` and each drone count
N (leader included), the compile time and the median of ``--repeats`` timed blocks, all
methods of one N alternating block by block so that a shared machine's drift hits them
alike. Random swarms, about half of each follower's candidates in range.

    python benchmarks/select_nearest.py [--agents 7,13] [--batch 4096] [--methods sort,topk,network]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from resform.allocator import tune_malloc
from resform.simulation.observation import SELECT_METHODS, follower_self_mask, measure


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", default="7,13", help="comma-separated N (leader + followers)")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--n-max", type=int, default=6, help="neighbour buffer size")
    ap.add_argument("--methods", default=",".join(SELECT_METHODS))
    ap.add_argument("--calls", type=int, default=50, help="calls per timed block")
    ap.add_argument("--repeats", type=int, default=10, help="timed blocks per method")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tune_malloc()
    methods = [m for m in args.methods.split(",") if m]
    print(f"B={args.batch} n_max={args.n_max} threads={torch.get_num_threads()} "
          f"torch={torch.__version__}")
    for n in (int(x) for x in args.agents.split(",")):
        gen = torch.Generator().manual_seed(n)
        B, F = args.batch, n - 1
        pos = torch.rand(B, n, 3, generator=gen) * 1.2  # d_c 0.8: about half in range
        vel = torch.randn(B, n, 3, generator=gen)
        acc = torch.randn(B, 3, generator=gen)
        link = torch.rand(B, F, generator=gen) > 0.3
        offsets = torch.randn(n, 3, generator=gen)
        offsets[0] = 0.0
        self_mask = follower_self_mask(F)
        n_max = min(args.n_max, n)
        fns = {}
        with torch.inference_mode():
            for m in methods:
                def call(p, v, a, lk, m=m, off=offsets, k=n_max, sm=self_mask):
                    return measure(p, v, a, lk, off, 0.8, k, self_mask=sm, select=m)
                fn = torch.compile(call, fullgraph=True, dynamic=False,
                                   options={"cpp.simdlen": 1})
                t0 = time.perf_counter()
                fn(pos, vel, acc, link)
                fns[m] = (fn, time.perf_counter() - t0)
            times: dict[str, list[float]] = {m: [] for m in methods}
            for _ in range(args.repeats):
                for m, (fn, _) in fns.items():
                    t0 = time.perf_counter()
                    for _ in range(args.calls):
                        fn(pos, vel, acc, link)
                    times[m].append((time.perf_counter() - t0) / args.calls * 1e3)
        for m in methods:
            t = times[m]
            print(f"N={n:3d}  {m:8s}  {statistics.median(t):8.3f} ms per call (blocks "
                  f"{min(t):.3f}-{max(t):.3f})  compile {fns[m][1]:5.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
