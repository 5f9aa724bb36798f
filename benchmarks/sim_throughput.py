"""Simulator throughput: agent-steps per second of the full ``step`` on the ``circle`` mission.

Every step computes the whole :class:`~resform.simulation.core.StepOutput` (state,
measurements, dual-mode observation, reward, metrics) from random follower actions in
[-1, 1]. Agent-steps count every drone, the scripted leader included (B x N x steps, N = 7
on ``circle``); follower-steps count only the F = 6 policy-driven drones. Warm-up steps
(and, in compiled mode, compilation) are excluded from the timing. When an episode ends
(all environments end together: fixed length), the batch is reset inside the timed loop,
as a training loop would. The timed steps run in ``--repeats`` blocks and the median block
is the figure (every block's rate is printed as a range and kept in ``--json``). glibc's
malloc is tuned first, as every ``resform`` command and trainer does
(:mod:`resform.allocator`; ``RESFORM_MALLOC_TUNING=0`` measures without).

Usage::

    python benchmarks/sim_throughput.py --mode eager
    python benchmarks/sim_throughput.py --mode compiled --json sim.json
    python benchmarks/sim_throughput.py --mode auto --batches 1,64,1024,4096 --steps 300
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

from resform.allocator import tune_malloc
from resform.simulation.core import STEP_MODES, SimParams, make_step_fn, reset, step
from resform.simulation.scenario import load_scenario

ACTION_POOL = 16  # distinct random action tensors cycled through (drawn outside the timing)


def _load() -> str:
    try:
        la = os.getloadavg()
    except OSError:
        return "n/a"
    return f"{la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"


def bench_batch(params: SimParams, fn, batch: int, steps: int, warmup: int,
                seed: int, repeats: int = 1) -> tuple[list[float], float]:
    """Run ``warmup`` steps, then ``repeats`` timed blocks of ``steps`` steps; returns
    (seconds of each block, first-call seconds)."""
    gen = torch.Generator().manual_seed(seed)
    F = params.scenario.n_followers
    actions = [2.0 * torch.rand(batch, F, 4, generator=gen) - 1.0 for _ in range(ACTION_POOL)]
    with torch.inference_mode():
        state = reset(params, batch, gen).state
        t0 = time.perf_counter()
        out = fn(params, state, actions[0])
        first = time.perf_counter() - t0
        state = out.state
        for k in range(1, warmup):
            out = fn(params, state, actions[k % ACTION_POOL])
            state = reset(params, batch, gen).state if bool(out.done[0]) else out.state
        blocks = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for k in range(steps):
                out = fn(params, state, actions[k % ACTION_POOL])
                # every environment is at the same step, so done[0] stands for the batch
                state = reset(params, batch, gen).state if bool(out.done[0]) else out.state
            blocks.append(time.perf_counter() - t0)
    return blocks, first


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=(*STEP_MODES, "reference"), default="auto",
                    help="eager: make_step_fn(compiled=False); compiled: torch.compile; auto: "
                         "compiled, falling back to eager; reference: the plain step()")
    ap.add_argument("--batches", default="1,64,1024,4096",
                    help="comma-separated batch sizes (default: 1,64,1024,4096)")
    ap.add_argument("--steps", type=int, default=200, help="timed steps per batch size")
    ap.add_argument("--warmup", type=int, default=20, help="untimed steps per batch size")
    ap.add_argument("--repeats", type=int, default=5,
                    help="timed blocks of --steps steps per batch size; the median block is "
                         "reported (a shared VM's speed drifts by tens of percent)")
    ap.add_argument("--scenario", default="circle", help="mission name or TOML path")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", metavar="FILE", help="write {'agent_steps_per_s': {B: ...}}")
    args = ap.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    malloc = tune_malloc()  # as every resform command does (resform.allocator)
    batches = [int(b) for b in args.batches.split(",") if b.strip()]
    scen = load_scenario(args.scenario)
    params = SimParams.from_scenario(scen)
    N, F = scen.n_agents, scen.n_followers
    if args.mode == "reference":
        fn, mode = step, "reference"
    else:
        fn = make_step_fn(params, args.mode)
        mode = fn.mode
    print(f"scenario={scen.name} N={N} (F={F} followers + leader) mode={args.mode} "
          f"torch={torch.__version__} threads={torch.get_num_threads()} "
          f"steps={args.steps} warmup={args.warmup} loadavg={_load()}", flush=True)

    results: dict[str, float] = {}
    spread: dict[str, list[float]] = {}
    for batch in batches:
        blocks, first = bench_batch(params, fn, batch, args.steps, args.warmup, args.seed,
                                    args.repeats)
        if args.mode != "reference":
            mode = fn.mode  # "auto" may have fallen back to eager
        elapsed = statistics.median(blocks)
        agent = batch * N * args.steps / elapsed
        follower = batch * F * args.steps / elapsed
        results[str(batch)] = agent
        spread[str(batch)] = [batch * N * args.steps / t for t in blocks]
        lo, hi = min(spread[str(batch)]), max(spread[str(batch)])
        print(f"B={batch:5d}  {agent:14,.0f} agent-steps/s  {follower:14,.0f} follower-steps/s"
              f"  {elapsed / args.steps * 1e3:8.3f} ms/step  first call {first:6.2f} s"
              f"  [{mode}]  blocks {lo / 1e6:.2f}-{hi / 1e6:.2f} M", flush=True)
    print(f"mode used: {mode}; torch.get_num_threads() = {torch.get_num_threads()}; "
          f"malloc tuned: {malloc}; loadavg={_load()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"agent_steps_per_s": results, "agent_steps_per_s_blocks": spread,
                       "repeats": args.repeats, "malloc_tuned": malloc, "mode": mode,
                       "threads": torch.get_num_threads(), "scenario": scen.name,
                       "steps": args.steps}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
