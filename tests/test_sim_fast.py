"""The opt-in fast step (``make_step_fn``) against the eager reference ``step``.

The eager fast path and every neighbour-selection method are checked on two scenarios; the
compiled path (``torch.compile``, tens of seconds on a 2-core CPU) is checked on one
scenario only, and skipped when ``RESFORM_SKIP_COMPILE=1``.
"""

from __future__ import annotations

import os
import sys

import pytest
import torch

from resform.simulation.core import SimParams, Simulator, make_step_fn, reset, step
from resform.simulation.observation import select_nearest, sorting_network
from resform.simulation.scenario import load_scenario, validate_scenario_dict

STEPS = 50
ATOL = 1e-5


def two_attackers():
    """8 followers (N = 9), a buffer smaller than the other drones (n_max 4 < 8), a
    figure-eight leader and two jittered attackers, one of them on a subset of followers."""
    return validate_scenario_dict({
        "name": "two-attackers",
        "episode_steps": 30,  # episodes end inside the 50 steps: exercises done / clamping
        "comm_range": 1.2,
        "collision_distance": 0.3,
        "n_max": 4,
        "formation": {"offsets": [[-0.5, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 1.0, 0.0],
                                  [-0.5, 2.0, 0.0], [0.0, 2.0, 0.0], [0.5, 2.0, 0.0],
                                  [-0.25, 1.5, 0.3], [0.25, 1.5, -0.3]]},
        "leader": {"trajectories": [{"type": "figure_eight"}, {"type": "circle"}],
                   "spawn": {"kind": "ball", "center": [0.0, 3.0, 0.0], "radius": 0.5}},
        "followers": {"spawn": {"kind": "ball", "radius": 0.4}},
        "attackers": [
            {"position": [0.0, 4.0, 0.0], "range": 2.0, "targets": [1, 3, 5],
             "jitter": [1.0, 1.0, 0.5]},
            {"position": [1.0, 2.0, 0.0], "range": 1.5, "jitter": [0.5, 0.5, 0.0]},
        ],
    })


SCENARIOS = {"circle": lambda: load_scenario("circle"), "two-attackers": two_attackers}


def _flat(out) -> dict[str, torch.Tensor]:
    """Every tensor of a StepOutput, by name."""
    d = {}
    for group in ("state", "meas", "obs"):
        nt = getattr(out, group)
        for k, v in nt._asdict().items():
            d[f"{group}.{k}"] = v
    d["reward"], d["done"] = out.reward, out.done
    for k, v in out.metrics.items():
        d[f"metrics.{k}"] = v
    return d


def _assert_same(ref, got, where: str) -> None:
    a, b = _flat(ref), _flat(got)
    assert a.keys() == b.keys()
    for k in a:
        x, y = a[k], b[k]
        assert x.shape == y.shape and x.dtype == y.dtype, f"{where} {k}: {x.shape} {x.dtype} " \
                                                          f"vs {y.shape} {y.dtype}"
        if x.dtype.is_floating_point:
            torch.testing.assert_close(y, x, atol=ATOL, rtol=0, msg=f"{where} {k}")
        else:
            assert torch.equal(x, y), f"{where} {k}"


def _compare(scen, fast, batch: int = 32, seed: int = 0, steps: int = STEPS) -> None:
    """Run the reference and the fast path side by side from the same state; at every step
    compare, then continue both from the reference state (no drift accumulates)."""
    params = SimParams.from_scenario(scen)
    fn = fast(params)
    gen = torch.Generator().manual_seed(seed)
    state = reset(params, batch, gen).state
    for t in range(steps):
        action = 2.5 * torch.rand(batch, scen.n_followers, 4, generator=gen) - 1.25  # some clip
        ref = step(params, state, action)
        got = fn(params, state, action)
        _assert_same(ref, got, f"{scen.name} step {t}")
        state = reset(params, batch, gen).state if bool(ref.done[0]) else ref.state


@pytest.mark.parametrize("name", sorted(SCENARIOS))
@pytest.mark.parametrize("select", ["sort", "topk", "network"])
def test_eager_fast_path_matches_reference(name, select):
    _compare(SCENARIOS[name](), lambda p: make_step_fn(p, compiled=False, select=select))


def test_fast_path_long_run_same_trajectory():
    """Chained on its own outputs (not re-synchronised), the eager fast path stays on the
    reference trajectory."""
    scen = two_attackers()
    params = SimParams.from_scenario(scen)
    fn = make_step_fn(params, compiled=False, select="network")
    gen = torch.Generator().manual_seed(3)
    s_ref = s_fast = reset(params, 16, gen).state
    for _ in range(STEPS):
        a = 2.0 * torch.rand(16, scen.n_followers, 4, generator=gen) - 1.0
        ref, got = step(params, s_ref, a), fn(params, s_fast, a)
        _assert_same(ref, got, "chained")
        s_ref, s_fast = ref.state, got.state


def test_select_methods_agree_and_break_ties_by_id():
    gen = torch.Generator().manual_seed(1)
    # distances on a coarse grid: many exact ties
    d = torch.randint(0, 4, (64, 5, 7), generator=gen).float() * 0.25
    in_range = (d <= 0.5) & (torch.rand(64, 5, 7, generator=gen) < 0.8)
    for n_max in (1, 3, 6):
        idx_s, m_s = select_nearest(d, in_range, n_max, "sort")
        idx_r, m_r = select_nearest(d, in_range, n_max, "network")
        assert torch.equal(m_s, m_r)
        assert torch.equal(torch.where(m_s, idx_s, -1), torch.where(m_r, idx_r, -1))
        # nearest first, then lower id
        key = torch.where(m_s, torch.gather(d, -1, idx_s) * 100 + idx_s, float("inf"))
        assert (key[..., 1:] >= key[..., :-1]).all()
        _, m_t = select_nearest(d, in_range, n_max, "topk")
        assert torch.equal(m_t, m_s)
    with pytest.raises(ValueError):
        select_nearest(d, in_range, 2, "bogus")


def test_make_step_fn_rejects_other_params_and_bad_mode():
    scen = load_scenario("circle")
    p1, p2 = SimParams.from_scenario(scen), SimParams.from_scenario(scen)
    fn = make_step_fn(p1)
    st = reset(p1, 2, torch.Generator().manual_seed(0)).state
    with pytest.raises(ValueError):
        fn(p2, st, torch.zeros(2, scen.n_followers, 4))
    with pytest.raises(ValueError):
        make_step_fn(p1, compiled="fast")
    assert fn.mode == "eager"


def test_cached_masks():
    p = SimParams.from_scenario(load_scenario("circle"))
    N = p.scenario.n_agents
    assert torch.equal(p.not_self, ~torch.eye(N, dtype=torch.bool))
    assert p.follower_self.shape == (N - 1, N)
    assert torch.equal(p.follower_self.nonzero()[:, 1], torch.arange(1, N))


@pytest.mark.skipif(os.environ.get("RESFORM_SKIP_COMPILE") == "1",
                    reason="RESFORM_SKIP_COMPILE=1")
def test_compiled_fast_path_matches_reference():
    """torch.compile (inductor) of the whole step, on the scenario with more structure
    (two attackers, n_max < N - 1, episode ends, trajectory list). One compilation
    (fixed batch), then 50 compared steps."""
    fn_holder = {}

    def build(p):
        fn_holder["fn"] = make_step_fn(p, compiled=True, dynamic=False)
        return fn_holder["fn"]

    _compare(two_attackers(), build, batch=32)
    assert fn_holder["fn"].mode == "compiled"


def test_simulator_fast_flag():
    scen = two_attackers()
    ref, fast = Simulator(scen, seed=4), Simulator(scen, seed=4, compiled="eager")
    s_ref, s_fast = ref.reset(8).state, fast.reset(8).state
    a = torch.zeros(8, scen.n_followers, 4)
    _assert_same(ref.step(s_ref, a), fast.step(s_fast, a), "Simulator")


@pytest.mark.parametrize("n,n_keep", [(1, 1), (2, 1), (5, 5), (7, 6), (8, 3), (13, 6), (26, 6)])
def test_sorting_network_sorts_the_kept_outputs(n, n_keep):
    """Every kept position ends with the right order statistic, on random inputs with ties,
    and a sorted input needs no swap (the comparators face the right way)."""
    pairs = sorting_network(n, n_keep)
    assert all(0 <= a < b < n for a, b in pairs)
    gen = torch.Generator().manual_seed(n)
    for trial in range(300):
        vals = torch.randint(0, 5 if trial % 2 else 1000, (n,), generator=gen).tolist()
        out = list(vals)
        for a, b in pairs:
            if out[b] < out[a]:
                out[a], out[b] = out[b], out[a]
        assert out[:n_keep] == sorted(vals)[:n_keep]
    assert len(sorting_network(7, 6)) == 16 and len(sorting_network(26, 6)) < len(
        sorting_network(26, 26))


def test_tune_malloc_is_idempotent_and_can_be_turned_off(monkeypatch):
    from resform import allocator

    first = allocator.tune_malloc()
    assert isinstance(first, bool) and allocator.tune_malloc() is first
    monkeypatch.setattr(allocator, "_done", None)
    monkeypatch.setenv("RESFORM_MALLOC_TUNING", "0")
    assert allocator.tune_malloc() is False
    if sys.platform.startswith("linux") and os.path.exists("/lib/x86_64-linux-gnu/libc.so.6"):
        assert first is True  # glibc takes both values
