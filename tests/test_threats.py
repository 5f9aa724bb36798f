"""Attack models, random link loss, sensing and actuation imperfections.

``docs/scenarios.md`` ("Attack models", "Sensing and actuation") describes each mechanism;
these tests hold the code to it: every new field is validated with its path in the
message, a scenario with the sections present but off runs exactly as without them, the
scenario writer round-trips every section, and each mechanism has a toy case with a known
answer (a hovering leader, followers spawned exactly on their slots, attackers whose range
covers everyone). The compiled step is compared with the eager one on a scenario that
combines the mechanisms (skipped with ``RESFORM_SKIP_COMPILE=1``).

Step indexing: ``outs[0]`` is the reset (``state.step == 0``), ``outs[t]`` the output of the
t-th step (``state.step == t``).
"""

from __future__ import annotations

import copy
import math
import os
import tomllib

import pytest
import torch
from conftest import BASE, to_toml

from resform.simulation import rng
from resform.simulation.core import (
    SimParams,
    StepOutput,
    leader_reference,
    make_step_fn,
    reset,
    reset_where,
    step,
)
from resform.simulation.scenario import (
    MAX_DELAY_STEPS,
    Scenario,
    ScenarioError,
    load_scenario,
    scenario_to_dict,
    validate_scenario_dict,
)

DT = 0.02
FAR = 1e5  # an attacker range that covers every follower wherever it flies
B_PRIME = [0.3, -0.2, 0.1]  # a spoofing bias (m)


def toy(**top) -> dict:
    """conftest's BASE (3 followers exactly on their slots around a hovering leader at
    [0, 0, 1]) with 200-step episodes and top-level keys replaced."""
    raw = copy.deepcopy(BASE)
    raw["episode_steps"] = 200
    raw.update(copy.deepcopy(top))
    return raw


def att(**fields) -> dict:
    """An attacker at the leader's spawn whose range covers every follower."""
    return {"position": [0.0, 0.0, 1.0], "range": FAR, **fields}


def rollout(scen: Scenario | dict, steps: int, batch: int = 4, seed: int = 0,
            actions=None) -> tuple[SimParams, list[StepOutput]]:
    """Reset then ``steps`` eager steps; ``actions(t)`` gives step t's action (default 0)."""
    if isinstance(scen, dict):
        scen = validate_scenario_dict(scen)
    params = SimParams.from_scenario(scen)
    out = reset(params, batch, torch.Generator().manual_seed(seed))
    outs = [out]
    for t in range(steps):
        a = torch.zeros(batch, scen.n_followers, 4) if actions is None else actions(t)
        out = step(params, out.state, a)
        outs.append(out)
    return params, outs


def random_actions(batch: int, n_followers: int, steps: int, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    acts = [2.0 * torch.rand(batch, n_followers, 4, generator=gen) - 1.0 for _ in range(steps)]
    return acts.__getitem__


def metric(outs: list[StepOutput], name: str) -> torch.Tensor:
    """``[T + 1, B, ...]`` the metric over the reset and every step."""
    return torch.stack([o.metrics[name] for o in outs])


def series(outs: list[StepOutput], group: str, name: str) -> torch.Tensor:
    return torch.stack([getattr(getattr(o, group), name) for o in outs])


def true_leader_rel(o: StepOutput) -> torch.Tensor:
    """p_i - p_1 of the true state ``[B, F, 3]``."""
    return o.state.pos[:, 1:] - o.state.pos[:, :1]


# ---------------------------------------------------------------------------- validation


def _set_attacker(**fields):
    return lambda r: r.update(attackers=[att(**fields)])


BAD = [
    # [sensing]
    (lambda r: r.update(sensing={"position_noise": -0.1}), "sensing.position_noise",
     "must be >= 0"),
    (lambda r: r.update(sensing={"velocity_noise": math.nan}), "sensing.velocity_noise",
     "finite"),
    (lambda r: r.update(sensing={"velocity_noise": "0.1"}), "sensing.velocity_noise",
     "expected a number"),
    (lambda r: r.update(sensing={"delay": MAX_DELAY_STEPS + 1}), "sensing.delay",
     f"must be <= {MAX_DELAY_STEPS}"),
    (lambda r: r.update(sensing={"delay": -1}), "sensing.delay", "must be >= 0"),
    (lambda r: r.update(sensing={"delay": 1.5}), "sensing.delay", "expected an integer"),
    (lambda r: r.update(sensing={"delay": True}), "sensing.delay", "expected an integer"),
    (lambda r: r.update(sensing={"noise": 0.1}), "sensing.noise", "unknown field"),
    (lambda r: r.update(sensing=0.1), "sensing", "expected a table"),
    # [actuation]
    (lambda r: r.update(actuation={"delay": 2.0}), "actuation.delay", "expected an integer"),
    (lambda r: r.update(actuation={"delay": 500}), "actuation.delay", "must be <= 100"),
    (lambda r: r.update(actuation={"rate_limit": 0.0}), "actuation.rate_limit",
     "must be > 0"),
    (lambda r: r.update(actuation={"rate_limit": -2.0}), "actuation.rate_limit",
     "must be > 0"),
    (lambda r: r.update(actuation={"rate_limit": math.inf}), "actuation.rate_limit",
     "finite"),
    (lambda r: r.update(actuation={"lag": 1}), "actuation.lag", "unknown field"),
    # attackers: kind and the spoof-only fields
    (_set_attacker(kind="jam"), "attackers[0].kind", "must be one of dos, spoof"),
    (_set_attacker(bias=[0.1, 0.0, 0.0]), "attackers[0].bias", "only a spoofing attacker"),
    (_set_attacker(kind="dos", bias_rate=[0.1, 0.0, 0.0]), "attackers[0].bias_rate",
     "only a spoofing attacker"),
    (_set_attacker(velocity_bias=[0.1, 0.0, 0.0]), "attackers[0].velocity_bias",
     "only a spoofing attacker"),
    (_set_attacker(replay_delay=0.5), "attackers[0].replay_delay", "only a spoofing attacker"),
    (_set_attacker(kind="spoof"), "attackers[0].kind", "needs at least one of bias"),
    (_set_attacker(kind="spoof", replay_delay=0.005), "attackers[0].replay_delay",
     "rounds to no replay"),
    (_set_attacker(start=1.0, stop=1.005), "attackers[0].stop", "rounds to an empty window"),
    (_set_attacker(kind="spoof", bias=[0.1, 0.2]), "attackers[0].bias", "3 numbers"),
    (_set_attacker(kind="spoof", replay_delay=-0.5), "attackers[0].replay_delay",
     "must be >= 0"),
    # attackers: window
    (_set_attacker(start=-1.0), "attackers[0].start", "must be >= 0"),
    (_set_attacker(start=1.0, stop=0.5), "attackers[0].stop", "must be > start"),
    (_set_attacker(start=1.0, stop=1.0), "attackers[0].stop", "must be > start"),
    (_set_attacker(stop=0.0), "attackers[0].stop", "must be > 0"),
    # attackers: duty / bursts
    (_set_attacker(duty={"period": 1.0, "on": 1.5}), "attackers[0].duty.on", "must be <= 1"),
    (_set_attacker(duty={"period": 1.0, "on": 0.0}), "attackers[0].duty.on", "must be > 0"),
    (_set_attacker(duty={"period": 0.0, "on": 0.5}), "attackers[0].duty.period",
     "must be > 0"),
    (_set_attacker(duty={"period": 1.0, "on": 0.5, "phase": -0.1}), "attackers[0].duty.phase",
     "must be >= 0"),
    (_set_attacker(duty={"period": 1.0}), "attackers[0].duty.on", "missing (required)"),
    (_set_attacker(duty={"period": 1.0, "on": 0.5, "offset": 0.1}), "attackers[0].duty.offset",
     "unknown field"),
    (_set_attacker(duty={"period": 1.0, "on": 0.5}, bursts={"mean_on": 1.0, "mean_off": 1.0}),
     "attackers[0].bursts", "at most one"),
    (_set_attacker(bursts={"mean_on": -1.0, "mean_off": 1.0}), "attackers[0].bursts.mean_on",
     "must be > 0"),
    (_set_attacker(bursts={"mean_on": 1.0}), "attackers[0].bursts.mean_off",
     "missing (required)"),
    # attackers: moving, jamming messages, unknown keys
    (_set_attacker(trajectory={"type": "spiral"}), "attackers[0].trajectory.type",
     "must be one of"),
    (_set_attacker(trajectory={"type": "circle", "radius": -1.0}),
     "attackers[0].trajectory.radius", "must be > 0"),
    (_set_attacker(jam_messages=1), "attackers[0].jam_messages", "expected true or false"),
    (_set_attacker(speed=1.0), "attackers[0].speed", "unknown field"),
    (lambda r: r.update(attackers=[att(), att(duty={"period": 1.0, "on": 2.0})]),
     "attackers[1].duty.on", "must be <= 1"),
    # [link_loss]
    (lambda r: r.update(link_loss={"model": "markov", "p": 0.1}), "link_loss.model",
     "must be one of bernoulli, gilbert-elliott"),
    (lambda r: r.update(link_loss={"p": 0.1}), "link_loss.model", "missing (required)"),
    (lambda r: r.update(link_loss={"model": "bernoulli", "p": 1.5}), "link_loss.p",
     "must be <= 1"),
    (lambda r: r.update(link_loss={"model": "bernoulli", "p": -0.1}), "link_loss.p",
     "must be > 0"),
    (lambda r: r.update(link_loss={"model": "bernoulli"}), "link_loss.p", "missing (required)"),
    (lambda r: r.update(link_loss={"model": "bernoulli", "p": 0.1, "p_enter_bad": 0.1}),
     "link_loss.p_enter_bad", "unknown field"),
    (lambda r: r.update(link_loss={"model": "gilbert-elliott", "p_enter_bad": 1.2,
                                   "p_leave_bad": 0.5}), "link_loss.p_enter_bad",
     "must be <= 1"),
    (lambda r: r.update(link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.1}),
     "link_loss.p_leave_bad", "missing (required)"),
    (lambda r: r.update(link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.1,
                                   "p_leave_bad": 0.5, "loss_good": -0.1}),
     "link_loss.loss_good", "must be >= 0"),
    (lambda r: r.update(link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.1,
                                   "p_leave_bad": 0.5, "loss_bad": 1.01}),
     "link_loss.loss_bad", "must be <= 1"),
    (lambda r: r.update(link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.1,
                                   "p_leave_bad": 0.5, "p": 0.1}), "link_loss.p",
     "unknown field"),
    (lambda r: r.update(link_loss=0.3), "link_loss", "expected a table"),
    # [dynamics]
    (lambda r: r.update(dynamics={"preset": "tello"}), "dynamics.preset",
     "only the quadrotor model"),
    (lambda r: r.update(dynamics={"model": "point-mass", "preset": "crazyflie"}),
     "dynamics.preset", "only the quadrotor model"),
    (lambda r: r.update(dynamics={"model": "rigid-body"}), "dynamics.model",
     "must be one of point-mass, quadrotor"),
    (lambda r: r.update(dynamics={"model": "quadrotor", "preset": "mavic"}), "dynamics.preset",
     "must be one of tello, crazyflie"),
    # top level
    (lambda r: r.update(threats={}), "threats", "unknown field"),
]


@pytest.mark.parametrize(("mutate", "path", "reason"), BAD,
                         ids=[f"{p}:{r}" for _, p, r in BAD])
def test_bad_values_name_the_field(mutate, path, reason):
    raw = toy()
    mutate(raw)
    with pytest.raises(ScenarioError) as exc:
        validate_scenario_dict(raw)
    msg = str(exc.value)
    assert msg.startswith(f"scenario field '{path}': "), msg
    assert reason in msg, msg


def test_error_message_exact_and_file_prefixed(tmp_path):
    raw = toy(attackers=[att(duty={"period": 1.0, "on": 1.5})])
    with pytest.raises(ScenarioError) as exc:
        validate_scenario_dict(raw)
    assert str(exc.value) == "scenario field 'attackers[0].duty.on': must be <= 1, got 1.5"
    raw = toy(link_loss={"model": "bernoulli", "p": 1.5})
    path = tmp_path / "lossy.toml"
    path.write_text(to_toml(raw))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert str(exc.value).startswith("lossy.toml: scenario field 'link_loss.p': must be <= 1")


def test_good_values_parse_with_documented_defaults():
    s = validate_scenario_dict(toy(
        attackers=[att(kind="spoof", replay_delay=0.5),
                   att(duty={"period": 2.0, "on": 0.5}, start=1.0, stop=3.0),
                   att(targets="all", bursts={"mean_on": 0.5, "mean_off": 1.0},
                       jam_messages=True, trajectory={"type": "line_x"})],
        link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.1, "p_leave_bad": 0.4},
        sensing={"delay": MAX_DELAY_STEPS}, actuation={"rate_limit": 5.0},
        dynamics={"model": "quadrotor", "preset": "crazyflie"}))
    spoof, dos, burst = s.attackers
    assert spoof.kind == "spoof" and spoof.bias == (0.0, 0.0, 0.0) and spoof.replay_delay == 0.5
    assert dos.kind == "dos" and dos.duty.phase == 0.0 and (dos.start, dos.stop) == (1.0, 3.0)
    assert burst.targets is None and burst.jam_messages and burst.trajectory.type == "line_x"
    assert burst.trajectory.params == {"length": 4.0, "period": 8.0}
    ll = s.link_loss
    assert (ll.model, ll.loss_good, ll.loss_bad) == ("gilbert-elliott", 0.0, 1.0)
    assert s.sensing.delay == MAX_DELAY_STEPS and s.sensing.position_noise == 0.0
    assert s.actuation.delay == 0 and s.actuation.rate_limit == 5.0
    assert (s.dynamics.model, s.dynamics.preset) == ("quadrotor", "crazyflie")
    # quadrotor without a preset: the Tello's; absent sections: everything off
    s2 = validate_scenario_dict(toy(dynamics={"model": "quadrotor"}))
    assert s2.dynamics.preset == "tello"
    plain = validate_scenario_dict(toy())
    assert plain.link_loss is None and plain.actuation.rate_limit is None
    assert plain.sensing.delay == 0 and plain.dynamics.model == "point-mass"
    bern = validate_scenario_dict(toy(link_loss={"model": "bernoulli", "p": 1.0}))
    assert (bern.link_loss.model, bern.link_loss.loss_good) == ("bernoulli", 1.0)


# ------------------------------------------------------------- present but off == absent


def _circle_off(variant: str) -> tuple[Scenario, Scenario]:
    base = load_scenario("circle")
    raw = scenario_to_dict(base)
    a = raw["attackers"][0]
    a.update(kind="dos", start=0.0, jam_messages=False)
    if variant == "window-duty-hover":
        a.update(stop=1e5, duty={"period": 1.0, "on": 1.0, "phase": 0.0},
                 trajectory={"type": "hover"})
    elif variant == "bursts-always-on":
        # switching off has probability dt / 1e6 = 2e-8, below the smallest uniform draw
        # (2^-25); the chain starts on with probability 1.0 in float32
        a.update(bursts={"mean_on": 1e6, "mean_off": 1e-6})
    elif variant == "idle-spoofer":
        raw["attackers"].append({"position": [100.0, 100.0, 100.0], "range": 0.1,
                                 "kind": "spoof", "bias": [0.0, 0.0, 0.0],
                                 "velocity_bias": [0.0, 0.0, 0.0]})
    raw["sensing"] = {"position_noise": 0.0, "velocity_noise": 0.0, "delay": 0}
    raw["actuation"] = {"delay": 0}
    raw["dynamics"]["model"] = "point-mass"
    return base, validate_scenario_dict(raw)


def _flags(tp) -> tuple:
    return (tp.moving, tp.windowed, tp.duty, tp.bursts, tp.spoof, tp.replay, tp.jam_messages,
            tp.loss)


@pytest.mark.parametrize("variant", ["window-duty-hover", "bursts-always-on", "idle-spoofer"])
def test_sections_present_but_off_change_nothing(variant):
    base, off = _circle_off(variant)
    assert off != base  # the sections are really there, and switch their code paths on
    assert _flags(SimParams.from_scenario(off).threats) != \
        _flags(SimParams.from_scenario(base).threats)
    steps, batch = 50, 8
    acts = random_actions(batch, base.n_followers, steps, seed=7)
    _, ref = rollout(base, steps, batch, seed=3, actions=acts)
    _, got = rollout(off, steps, batch, seed=3, actions=acts)
    for t, (r, g) in enumerate(zip(ref, got, strict=True)):
        for name in ("pos", "vel", "yaw", "step"):
            assert torch.equal(getattr(r.state, name), getattr(g.state, name)), (t, name)
        if variant != "idle-spoofer":  # one more attacker: its own rows in the state
            assert torch.equal(r.state.attacker_pos, g.state.attacker_pos), t
        for name, v in r.meas._asdict().items():
            assert torch.equal(v, getattr(g.meas, name)), (t, name)
        for name, v in r.obs._asdict().items():
            assert torch.equal(v, getattr(g.obs, name)), (t, name)
        assert torch.equal(r.reward, g.reward) and torch.equal(r.done, g.done), t
        assert r.metrics.keys() == g.metrics.keys()
        for name, v in r.metrics.items():
            assert torch.equal(v, g.metrics[name]), (t, name)
    assert bool(metric(ref, "attacked").any())  # the paper's jammer does act here


def test_paper_scenario_runs_the_paper_computation():
    tp = SimParams.from_scenario(load_scenario("circle")).threats
    assert not (tp.moving or tp.windowed or tp.duty or tp.bursts or tp.spoof or tp.replay
                or tp.jam_messages or tp.random) and tp.loss is None


# -------------------------------------------------------------------------------- round trip


def _everything() -> dict:
    raw = toy(
        attackers=[
            att(kind="dos", targets=[0, 2], jitter=[0.1, 0.1, 0.0], target_probability=0.5,
                trajectory={"type": "circle", "radius": 1.5, "omega": 0.5, "tilt": 30.0},
                start=0.5, stop=2.5, duty={"period": 1.0, "on": 0.25, "phase": 0.1},
                jam_messages=True),
            att(range=2.0, bursts={"mean_on": 0.3, "mean_off": 0.9}),
            att(kind="spoof", targets=[1], bias=B_PRIME, bias_rate=[0.01, 0.0, -0.02],
                velocity_bias=[0.1, 0.0, 0.0], replay_delay=0.4, start=1.0),
        ],
        link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.05, "p_leave_bad": 0.25,
                   "loss_good": 0.01, "loss_bad": 0.9},
        sensing={"position_noise": 0.02, "velocity_noise": 0.05, "delay": 3},
        actuation={"delay": 2, "rate_limit": 4.0},
        dynamics={"model": "quadrotor", "preset": "crazyflie", "tau": 0.05},
    )
    return raw


@pytest.mark.parametrize("loss", ["gilbert-elliott", "bernoulli"])
def test_round_trip_every_section(loss, tmp_path):
    raw = _everything()
    if loss == "bernoulli":
        raw["link_loss"] = {"model": "bernoulli", "p": 0.2}
    s = validate_scenario_dict(raw, name="everything")
    d = scenario_to_dict(s)
    assert validate_scenario_dict(copy.deepcopy(d)) == s
    # through TOML text too (the dict is TOML-serialisable)
    path = tmp_path / "everything.toml"
    path.write_text(to_toml(d))
    assert tomllib.loads(path.read_text()) == d
    assert load_scenario(path) == s
    # with_ goes through the same writer
    assert s.with_(episode_steps=30).attackers == s.attackers
    assert s.with_(episode_steps=30).link_loss == s.link_loss


def test_round_trip_spoofer_with_zero_bias():
    s = validate_scenario_dict(toy(attackers=[att(kind="spoof", bias=[0.0, 0.0, 0.0])]))
    assert validate_scenario_dict(scenario_to_dict(s)) == s


def test_writer_leaves_out_the_sections_that_are_off():
    d = scenario_to_dict(load_scenario("circle"))
    assert "link_loss" not in d and d["sensing"] == {} and d["actuation"] == {}
    assert "model" not in d["dynamics"] and "preset" not in d["dynamics"]
    assert set(d["attackers"][0]) == {"position", "range", "targets", "jitter",
                                      "target_probability"}


# ------------------------------------------------------------------------------ link loss


def test_bernoulli_loss_fraction():
    raw = toy(link_loss={"model": "bernoulli", "p": 0.3})
    _, outs = rollout(raw, 200, batch=64)
    down = metric(outs, "attacked")
    assert abs(down.float().mean().item() - 0.3) < 0.015
    # independent per follower and per step: no correlation between consecutive steps
    x = down.float()
    c = ((x[1:] - 0.3) * (x[:-1] - 0.3)).mean().item() / 0.21
    assert abs(c) < 0.03
    # the follower sees it: leader data zero and flag down; the metric is ~link_up
    for o in outs[:5]:
        assert torch.equal(o.metrics["attacked"], ~o.meas.link_up)
        assert torch.equal(o.meas.leader_rel == 0, (~o.meas.link_up)[..., None].expand(-1, -1, 3)
                           | (true_leader_rel(o) == 0))
    # reproducible per seed, different across seeds
    _, again = rollout(raw, 30, batch=64)
    _, other = rollout(raw, 30, batch=64, seed=1)
    assert torch.equal(metric(again, "attacked"), down[:31])
    assert not torch.equal(metric(other, "attacked"), down[:31])


def test_gilbert_elliott_stationary_loss_and_bursts():
    pe, pl, lg, lb = 0.05, 0.2, 0.1, 0.8
    raw = toy(link_loss={"model": "gilbert-elliott", "p_enter_bad": pe, "p_leave_bad": pl,
                         "loss_good": lg, "loss_bad": lb})
    _, outs = rollout(raw, 300, batch=64)
    down = metric(outs, "attacked")
    bad = series(outs, "state", "link_bad")
    pi_bad = pe / (pe + pl)  # 0.2
    assert abs(bad.float().mean().item() - pi_bad) < 0.03
    expected = (1 - pi_bad) * lg + pi_bad * lb  # 0.24
    assert abs(down.float().mean().item() - expected) < 0.03
    assert abs(down[bad].float().mean().item() - lb) < 0.03
    assert abs(down[~bad].float().mean().item() - lg) < 0.02
    # mean dwell in the bad state: 1 / p_leave_bad = 5 steps
    b = bad.float()
    entries = ((b[1:] == 1) & (b[:-1] == 0)).sum().item()
    assert 4.0 < b[1:].sum().item() / entries < 6.0
    # bursty: a loss is followed by a loss more often than on average
    x = down.float()
    p_after = (x[1:] * x[:-1]).sum() / x[:-1].sum()
    assert p_after.item() > expected + 0.1


# --------------------------------------------------------------------------- attack window


def test_window_start_stop():
    raw = toy(attackers=[att(start=0.2, stop=0.5)])
    _, outs = rollout(raw, 40, batch=2)
    down = metric(outs, "attacked")
    steps = torch.arange(41)
    want = (steps >= 10) & (steps < 25)
    assert torch.equal(down, want[:, None, None].expand_as(down))


def test_targets_all_large_range_attacks_everyone_listed_only_those():
    _, outs = rollout(toy(attackers=[att(targets="all")]), 20, batch=3)
    assert bool(metric(outs, "attacked").all())
    assert not bool(metric(outs, "spoofed").any())
    assert all(bool((o.meas.leader_rel == 0).all()) for o in outs)
    _, outs = rollout(toy(attackers=[att(targets=[1])]), 20, batch=3)
    down = metric(outs, "attacked")
    assert bool(down[..., 1].all()) and not bool(down[..., [0, 2]].any())


# ------------------------------------------------------------------------ duty and bursts


def test_duty_cycle_on_quarter():
    raw = toy(attackers=[att(duty={"period": 1.0, "on": 0.25})])
    _, outs = rollout(raw, 160, batch=2)
    down = metric(outs, "attacked")
    steps = torch.arange(161)
    want = (steps % 50) < 12.5  # on for t mod 1 s in [0, 0.25): steps 0..12 of every 50
    assert torch.equal(down, want[:, None, None].expand_as(down))
    # 13 of every 50 steps (t = 0, 0.02, ..., 0.24 s): on * period / dt, rounded up
    assert down[:150].float().mean().item() == pytest.approx(13 / 50)


def test_duty_cycle_with_phase_starts_on_time():
    raw = toy(attackers=[att(duty={"period": 1.0, "on": 0.25, "phase": 0.3})])
    _, outs = rollout(raw, 160, batch=1)
    down = metric(outs, "attacked")[:, 0, 0]
    steps = torch.arange(161)
    want = ((steps - 15) % 50) <= 12  # on for (t - 0.3) mod 1 in [0, 0.25)
    assert torch.equal(down, want), (down != want).nonzero().flatten().tolist()


def test_bursts_on_fraction_and_dwell():
    mean_on, mean_off = 0.2, 0.6
    raw = toy(attackers=[att(bursts={"mean_on": mean_on, "mean_off": mean_off})])
    _, outs = rollout(raw, 400, batch=64)
    down = metric(outs, "attacked")
    on = series(outs, "state", "attacker_on")[..., 0]  # [T + 1, B]
    # every follower is in range: attacked exactly when the chain is on
    assert torch.equal(down, on[..., None].expand_as(down))
    frac = mean_on / (mean_on + mean_off)
    assert abs(on.float().mean().item() - frac) < 0.04
    x = on.float()
    runs = ((x[1:] == 1) & (x[:-1] == 0)).sum().item()
    assert 8.5 < x[1:].sum().item() / runs < 11.5  # mean on-dwell mean_on / dt = 10 steps


# ----------------------------------------------------------------------- moving attacker


def test_moving_attacker_follows_its_trajectory():
    raw = toy(episode_steps=100,
              attackers=[att(position=[1.0, -1.0, 0.5], range=0.5,
                             trajectory={"type": "circle", "radius": 2.0, "omega": 1.0})])
    _, outs = rollout(raw, 110, batch=2)
    pos = series(outs, "state", "attacker_pos")[:, :, 0]  # [T + 1, B, 3]
    t = torch.arange(111, dtype=torch.float64).clamp(max=100) * DT  # stops at the episode end
    want = torch.stack([1.0 + 2.0 * torch.cos(t) - 2.0, -1.0 + 2.0 * torch.sin(t),
                        torch.full_like(t, 0.5)], dim=-1).float()
    torch.testing.assert_close(pos, want[:, None].expand_as(pos), atol=1e-4, rtol=0)
    assert torch.equal(pos[100], pos[110])


def test_moving_attacker_jams_from_where_it_is():
    raw = toy(attackers=[att(position=[-3.0, 1.0, 1.0], range=0.3,
                             trajectory={"type": "line_x", "length": 6.0, "period": 4.0})])
    _, outs = rollout(raw, 150, batch=1)
    for o in outs:
        d = torch.linalg.vector_norm(o.state.pos[:, 1:] - o.state.attacker_pos[:, :1], dim=-1)
        assert torch.equal(o.metrics["attacked"], d <= 0.3)
    down = metric(outs, "attacked")
    assert bool(down.any()) and not bool(down.all())
    assert bool(down[..., 0].any() and down[..., 2].any())  # it swept past every follower


# --------------------------------------------------------------------------------- spoofing


def test_spoof_bias_shifts_the_leader_the_follower_sees():
    raw = toy(attackers=[att(kind="spoof", bias=B_PRIME, velocity_bias=[0.2, 0.0, -0.1])])
    acts = random_actions(3, 3, 20)
    _, outs = rollout(raw, 20, batch=3, actions=acts)
    b = torch.tensor(B_PRIME)
    for o in outs:
        assert bool(o.metrics["spoofed"].all()) and not bool(o.metrics["attacked"].any())
        assert bool(o.meas.link_up.all())  # the flag stays up: the follower cannot tell
        # it believes the leader at p_1 + b: leader_rel = p_i - (p_1 + b)
        torch.testing.assert_close(o.meas.leader_rel, true_leader_rel(o) - b, atol=1e-6, rtol=0)
        torch.testing.assert_close(o.meas.leader_vel,
                                   o.state.vel[:, :1].expand(-1, 3, -1)
                                   + torch.tensor([0.2, 0.0, -0.1]), atol=1e-6, rtol=0)
        slot_err = o.obs.self_obs[..., 3:6]
        torch.testing.assert_close(slot_err, o.meas.leader_rel - o.meas.offsets, atol=1e-6,
                                   rtol=0)
        assert not bool(o.obs.nbr_mask.any())  # dual mode: link "up", buffer masked
        # the metrics record the truth
        err = torch.linalg.vector_norm(true_leader_rel(o) - o.meas.offsets, dim=-1)
        torch.testing.assert_close(o.metrics["formation_error"], err, atol=1e-6, rtol=0)


def test_spoof_bias_rate_ramps_from_start():
    rate = [0.5, 0.0, -0.25]
    raw = toy(attackers=[att(kind="spoof", bias=[0.1, 0.0, 0.0], bias_rate=rate, start=0.2)])
    _, outs = rollout(raw, 60, batch=2)
    spoofed = metric(outs, "spoofed")
    steps = torch.arange(61)
    assert torch.equal(spoofed, (steps >= 10)[:, None, None].expand_as(spoofed))
    for s, o in enumerate(outs):
        shift = true_leader_rel(o) - o.meas.leader_rel  # the bias the follower was fed
        want = torch.zeros(3) if s < 10 else (
            torch.tensor([0.1, 0.0, 0.0]) + torch.tensor(rate) * (s * DT - 0.2))
        torch.testing.assert_close(shift, want.expand_as(shift), atol=1e-5, rtol=0)


def test_spoof_replay_delivers_the_delayed_reference():
    raw = toy(leader={"trajectory": {"type": "circle", "radius": 1.0, "omega": 2.0},
                      "spawn": {"kind": "ball", "center": [0.0, 0.0, 1.0], "radius": 0.0}},
              attackers=[att(kind="spoof", replay_delay=0.2)])
    params, outs = rollout(raw, 40, batch=2)
    for s, o in enumerate(outs):
        assert bool(o.metrics["spoofed"].all()) and bool(o.meas.link_up.all())
        old = o.state._replace(step=torch.full_like(o.state.step, max(s - 10, 0)))
        p_ref, v_ref, a_ref = leader_reference(params, old)
        seen = o.state.pos[:, 1:] - o.meas.leader_rel  # where it believes the leader is
        torch.testing.assert_close(seen, p_ref[:, None].expand_as(seen), atol=1e-5, rtol=0)
        torch.testing.assert_close(o.meas.leader_vel, v_ref[:, None].expand(-1, 3, -1),
                                   atol=1e-6, rtol=0)
        torch.testing.assert_close(o.meas.leader_acc, a_ref[:, None].expand(-1, 3, -1),
                                   atol=1e-6, rtol=0)
    # the leader really moved: the replayed data is not the present
    last = outs[-1]
    assert (true_leader_rel(last) - last.meas.leader_rel).norm(dim=-1).min() > 0.1


# ---------------------------------------------------------------------------- several at once


def test_dos_and_spoof_together():
    """A jammer on follower 0 (from 0.2 s) and a spoofer on followers 0 and 1: the jammed
    link carries nothing, so follower 0 is spoofed until the jammer starts, then jammed;
    follower 1 is spoofed throughout; follower 2 is untouched."""
    raw = toy(attackers=[att(targets=[0], start=0.2),
                         att(kind="spoof", targets=[0, 1], bias=B_PRIME)])
    _, outs = rollout(raw, 30, batch=2)
    b = torch.tensor(B_PRIME)
    for s, o in enumerate(outs):
        jam = s >= 10
        att_, spf = o.metrics["attacked"], o.metrics["spoofed"]
        assert bool((att_[:, 0] == jam).all()) and bool((spf[:, 0] == (not jam)).all())
        assert bool(spf[:, 1].all()) and not bool(att_[:, 1].any())
        assert not bool(att_[:, 2].any() or spf[:, 2].any())
        rel, true = o.meas.leader_rel, true_leader_rel(o)
        want0 = torch.zeros_like(true[:, 0]) if jam else true[:, 0] - b
        torch.testing.assert_close(rel[:, 0], want0, atol=1e-6, rtol=0)
        torch.testing.assert_close(rel[:, 1], true[:, 1] - b, atol=1e-6, rtol=0)
        assert torch.equal(rel[:, 2], true[:, 2])


def test_two_spoofers_add_their_biases():
    b2 = [-0.05, 0.4, 0.0]
    raw = toy(attackers=[att(kind="spoof", bias=B_PRIME), att(kind="spoof", bias=b2,
                                                               targets=[2])])
    _, outs = rollout(raw, 5, batch=2)
    o = outs[-1]
    shift = true_leader_rel(o) - o.meas.leader_rel
    torch.testing.assert_close(shift[:, :2], torch.tensor(B_PRIME).expand(2, 2, 3), atol=1e-6,
                               rtol=0)
    torch.testing.assert_close(shift[:, 2], (torch.tensor(B_PRIME) + torch.tensor(b2))
                               .expand(2, 3), atol=1e-6, rtol=0)


def test_lost_packets_are_not_spoofed():
    raw = toy(attackers=[att(kind="spoof", bias=B_PRIME)],
              link_loss={"model": "bernoulli", "p": 0.4})
    _, outs = rollout(raw, 50, batch=16)
    down, spoofed = metric(outs, "attacked"), metric(outs, "spoofed")
    assert bool(down.any()) and torch.equal(spoofed, ~down)


# ---------------------------------------------------------------------------- message jamming


def test_jam_messages_in_range_only():
    raw = toy(attackers=[att(position=[-0.5, 1.0, 1.0], range=0.3, jam_messages=True),
                         att(kind="spoof", position=[0.5, 1.0, 1.0], range=0.3, bias=B_PRIME,
                             jam_messages=True),
                         att(position=[0.0, 1.0, 1.0], range=0.3)])  # no jam_messages
    _, outs = rollout(raw, 10, batch=2)
    cut = metric(outs, "messages_cut")
    want = torch.tensor([True, False, True])
    assert torch.equal(cut, want.expand_as(cut))
    assert torch.equal(metric(outs, "attacked"), torch.tensor([True, True, False])
                       .expand_as(cut))
    assert torch.equal(metric(outs, "spoofed"), torch.tensor([False, False, True])
                       .expand_as(cut))
    # neighbour sensing is never jammed: the buffer is as without message jamming
    _, plain = rollout(toy(attackers=[att(position=[-0.5, 1.0, 1.0], range=0.3),
                                      att(kind="spoof", position=[0.5, 1.0, 1.0], range=0.3,
                                          bias=B_PRIME),
                                      att(position=[0.0, 1.0, 1.0], range=0.3)]), 10, batch=2)
    assert not bool(metric(plain, "messages_cut").any())
    for o, p in zip(outs, plain, strict=True):
        assert torch.equal(o.meas.nbr_rel, p.meas.nbr_rel)
        assert torch.equal(o.meas.nbr_mask, p.meas.nbr_mask)


# ------------------------------------------------------------------------- sensing: delay


def test_sensing_delay_measures_the_state_of_d_steps_ago():
    D = 3
    raw = toy(sensing={"delay": D}, attackers=[att(targets=[2], start=0.3)])
    acts = random_actions(3, 3, 40)
    params, outs = rollout(raw, 40, batch=3, actions=acts)
    for s, o in enumerate(outs):
        old = outs[max(s - D, 0)].state  # the history starts as copies of the spawn
        assert torch.equal(o.meas.ego_vel, old.vel[:, 1:]), s
        up = o.meas.link_up[..., None].float()
        assert torch.equal(o.meas.leader_rel, (old.pos[:, 1:] - old.pos[:, :1]) * up), s
        assert torch.equal(o.meas.leader_vel, old.vel[:, :1].expand(-1, 3, -1) * up), s
        assert torch.equal(o.meas.leader_acc[:, 0], old.leader_acc * up[:, 0]), s
        # the link flag is not delayed: the jammer starts acting at step 15 exactly
        assert torch.equal(o.metrics["attacked"][:, 2], torch.full((3,), s >= 15)), s
        # the metrics record the true state
        err = torch.linalg.vector_norm(true_leader_rel(o) - o.meas.offsets, dim=-1)
        assert torch.equal(o.metrics["formation_error"], err)
    # the followers really moved, so the delay is visible
    assert not torch.equal(outs[-1].meas.ego_vel, outs[-1].state.vel[:, 1:])


# ------------------------------------------------------------------------- sensing: noise


def test_sensing_noise_std_and_seeding():
    sp, sv = 0.05, 0.1
    raw = toy(sensing={"position_noise": sp, "velocity_noise": sv})
    acts = random_actions(64, 3, 20)
    _, outs = rollout(raw, 20, batch=64, actions=acts)
    ev = torch.stack([o.meas.ego_vel - o.state.vel[:, 1:] for o in outs])
    # leader_rel = (p_i + n_i) - (p_1 + n_1): two independent noises
    ep = torch.stack([o.meas.leader_rel - true_leader_rel(o) for o in outs])
    assert abs(ev.std().item() - sv) < 0.05 * sv and abs(ev.mean().item()) < 0.01 * sv * 5
    assert abs(ep.std().item() - math.sqrt(2) * sp) < 0.05 * sp
    # fresh noise every step
    c = (ev[1:] * ev[:-1]).mean().item() / sv ** 2
    assert abs(c) < 0.05
    # exactly the counter-based draw of (key, step)
    o = outs[7]
    n = rng.normal(o.state.key, o.state.step, (4, 3), "velocity_noise")
    torch.testing.assert_close(o.meas.ego_vel, o.state.vel[:, 1:] + sv * n[:, 1:], atol=1e-6,
                               rtol=0)
    # reproducible for a seed, another seed another noise, the true state untouched
    _, again = rollout(raw, 20, batch=64, actions=acts)
    _, other = rollout(raw, 20, batch=64, seed=5, actions=acts)
    _, clean = rollout(toy(), 20, batch=64, actions=acts)
    for a, b, c_, d in zip(outs, again, other, clean, strict=True):
        assert torch.equal(a.meas.ego_vel, b.meas.ego_vel)
        assert torch.equal(a.meas.nbr_rel, b.meas.nbr_rel)
        assert torch.equal(a.state.pos, d.state.pos)
        assert torch.equal(a.metrics["formation_error"], d.metrics["formation_error"])
        assert not torch.equal(a.meas.ego_vel, c_.meas.ego_vel)


def test_counter_based_rng_does_not_depend_on_the_batch():
    keys = rng.new_keys(5, torch.Generator().manual_seed(0))
    steps = torch.tensor([0, 3, 3, 7, 100])
    u = rng.uniform(keys, steps, (4, 3), "loss")
    assert u.shape == (5, 4, 3) and bool(((u > 0) & (u < 1)).all())
    sub = rng.uniform(keys[[3, 1]], steps[[3, 1]], (4, 3), "loss")
    assert torch.equal(sub, u[[3, 1]])
    assert not torch.equal(u, rng.uniform(keys, steps, (4, 3), "bursts"))  # streams differ
    assert not torch.equal(u[1], u[2])  # same step, different key


# ------------------------------------------------------------------------------- actuation


def test_command_delay_shifts_the_response_by_k_steps():
    K = 3
    acts = random_actions(4, 3, 40)
    _, ref = rollout(toy(), 40, actions=acts)
    _, late = rollout(toy(actuation={"delay": K}), 40, actions=acts)
    for s in range(K + 1):  # the queue starts with zero actions: the followers wait
        assert torch.equal(late[s].state.vel[:, 1:], torch.zeros(4, 3, 3))
        assert torch.equal(late[s].state.pos[:, 1:], ref[0].state.pos[:, 1:])
    for s in range(40 - K + 1):
        assert torch.equal(late[s + K].state.vel[:, 1:], ref[s].state.vel[:, 1:]), s
        assert torch.equal(late[s + K].state.pos[:, 1:], ref[s].state.pos[:, 1:]), s
        assert torch.equal(late[s + K].state.yaw, ref[s].state.yaw), s
    # the leader does not wait
    assert torch.equal(late[10].state.pos[:, 0], ref[10].state.pos[:, 0])


def test_rate_limit_bounds_the_command_change():
    rate = 2.0
    dv = rate * DT
    acts = random_actions(8, 3, 60)
    _, outs = rollout(toy(actuation={"rate_limit": rate}), 60, batch=8, actions=acts)
    cmd = series(outs, "state", "last_cmd")  # [T + 1, B, F, 3] applied velocity commands
    assert torch.equal(cmd[0], torch.zeros(8, 3, 3))
    step_change = (cmd[1:] - cmd[:-1]).abs()
    assert bool((step_change <= dv + 1e-6).all())
    assert step_change.max().item() == pytest.approx(dv, abs=1e-6)  # the limit binds
    # a constant command is reached in a ramp of dv per step
    const = lambda t: torch.full((1, 3, 4), 0.5)  # noqa: E731 - 1.5 m/s on every axis
    _, outs = rollout(toy(actuation={"rate_limit": rate}), 50, batch=1, actions=const)
    ramp = series(outs, "state", "last_cmd")[:, 0, 0, 0]
    want = torch.clamp(torch.arange(51) * dv, max=1.5)
    torch.testing.assert_close(ramp, want, atol=1e-5, rtol=0)
    # the follower tracks the limited command: p'' = (v_cmd - v) / tau
    o0, o1 = outs[5], outs[6]
    tau = 0.1
    acc = (o1.state.last_cmd - o0.state.vel[:, 1:]) / tau
    torch.testing.assert_close(o1.state.vel[:, 1:], o0.state.vel[:, 1:] + acc * DT, atol=1e-6,
                               rtol=0)


def test_command_delay_and_rate_limit_together():
    """The rate limit acts on the delayed command: nothing moves for K steps, then the
    command ramps."""
    K, rate = 2, 1.0
    const = lambda t: torch.full((1, 3, 4), 1.0)  # noqa: E731
    _, outs = rollout(toy(actuation={"delay": K, "rate_limit": rate}), 10, batch=1,
                      actions=const)
    ramp = series(outs, "state", "last_cmd")[:, 0, 0, 0]
    want = torch.clamp(torch.arange(11) - K, min=0) * rate * DT
    torch.testing.assert_close(ramp, want.float(), atol=1e-6, rtol=0)


# ----------------------------------------------------------------------- per-env reset


def test_reset_where_with_every_mechanism():
    """Re-spawning some environments keeps the others' state (history, command queue, chains,
    keys) and gives the re-spawned ones a fresh start."""
    params = SimParams.from_scenario(_combined())
    gen = torch.Generator().manual_seed(0)
    out = reset(params, 6, gen)
    for _ in range(5):
        out = step(params, out.state, torch.rand(6, 3, 4, generator=gen) * 2 - 1)
    done = torch.tensor([True, False, False, True, False, False])
    fresh = reset(params, 2, torch.Generator().manual_seed(9))
    merged = reset_where(params, out, done, torch.Generator().manual_seed(9))
    for k, v in merged.state._asdict().items():
        assert torch.equal(v[~done], getattr(out.state, k)[~done]), k
        assert torch.equal(v[done], getattr(fresh.state, k)), k
    assert merged.state.past.shape[1] == 3 and merged.state.cmd_queue.shape[1] == 1
    nxt = step(params, merged.state, torch.zeros(6, 3, 4))
    assert torch.equal(nxt.state.step, torch.tensor([1, 6, 6, 1, 6, 6]))


# ----------------------------------------------------------------------- compiled == eager


def _combined(lean: bool = False) -> Scenario:
    """Every mechanism at once; ``lean``: the compiled test's subset (no bursts, no
    velocity noise: a smaller graph to compile), still moving, windowed, duty-cycled,
    message-jamming, spoofing, ramping and replaying attackers, Gilbert-Elliott loss, noisy
    delayed sensing and delayed rate-limited commands."""
    attackers = [
        att(position=[-1.0, 1.0, 1.0], range=1.0, targets=[0, 1],
            trajectory={"type": "line_x", "length": 2.0, "period": 2.0},
            start=0.1, stop=0.4, duty={"period": 0.2, "on": 0.5}, jam_messages=True),
        att(range=1.5, bursts={"mean_on": 0.1, "mean_off": 0.1}),
        att(kind="spoof", range=2.0, bias=B_PRIME, bias_rate=[0.1, 0.0, 0.0],
            velocity_bias=[0.0, 0.1, 0.0], start=0.1),
        att(kind="spoof", targets=[2], replay_delay=0.1),
    ]
    if lean:
        del attackers[1]
    return validate_scenario_dict(toy(
        episode_steps=25,
        leader={"trajectory": {"type": "figure_eight"},
                "spawn": {"kind": "ball", "center": [0.0, 0.0, 1.0], "radius": 0.2}},
        followers={"spawn": {"kind": "ball", "radius": 0.1}},
        attackers=attackers,
        link_loss={"model": "gilbert-elliott", "p_enter_bad": 0.2, "p_leave_bad": 0.3,
                   "loss_good": 0.05, "loss_bad": 0.7},
        sensing={"position_noise": 0.01, "velocity_noise": 0.0 if lean else 0.02, "delay": 2},
        actuation={"delay": 1, "rate_limit": 6.0},
    ))


def _assert_outputs_close(ref: StepOutput, got: StepOutput, where: str, atol: float) -> None:
    for group in ("state", "meas", "obs"):
        for k, x in getattr(ref, group)._asdict().items():
            y = getattr(getattr(got, group), k)
            assert x.shape == y.shape and x.dtype == y.dtype, f"{where} {group}.{k}"
            if x.dtype.is_floating_point:
                torch.testing.assert_close(y, x, atol=atol, rtol=0, msg=f"{where} {group}.{k}")
            else:
                assert torch.equal(x, y), f"{where} {group}.{k}"
    torch.testing.assert_close(got.reward, ref.reward, atol=atol, rtol=0)
    assert torch.equal(got.done, ref.done)
    assert ref.metrics.keys() == got.metrics.keys()
    for k, x in ref.metrics.items():
        if x.dtype.is_floating_point:
            torch.testing.assert_close(got.metrics[k], x, atol=atol, rtol=0, msg=f"{where} {k}")
        else:
            assert torch.equal(got.metrics[k], x), f"{where} {k}"


def _compare_combined(fn_of, steps: int, atol: float, lean: bool = False) -> None:
    scen = _combined(lean)
    params = SimParams.from_scenario(scen)
    fn = fn_of(params)
    batch = 8
    gen = torch.Generator().manual_seed(2)
    state = reset(params, batch, gen).state
    seen = {k: False for k in ("attacked", "spoofed", "messages_cut")}
    for t in range(steps):
        a = 2.5 * torch.rand(batch, scen.n_followers, 4, generator=gen) - 1.25
        ref = step(params, state, a)
        got = fn(params, state, a)
        _assert_outputs_close(ref, got, f"step {t}", atol)
        for k in seen:
            seen[k] |= bool(ref.metrics[k].any())
        state = reset(params, batch, gen).state if bool(ref.done[0]) else ref.state
    assert all(seen.values()), seen  # every mechanism showed up


def test_eager_fast_path_matches_reference_with_every_mechanism():
    _compare_combined(lambda p: make_step_fn(p, compiled=False, select="network"), 30, 0.0)


@pytest.mark.skipif(os.environ.get("RESFORM_SKIP_COMPILE") == "1",
                    reason="RESFORM_SKIP_COMPILE=1")
def test_compiled_matches_eager_with_every_mechanism():
    """torch.compile (inductor) of the step on the lean combined scenario (about 20 s of
    compilation on 2 cores): one compilation (fixed batch), then 30 steps compared to 1e-6,
    episodes ending inside."""
    holder = {}

    def build(p):
        holder["fn"] = make_step_fn(p, compiled=True, dynamic=False)
        return holder["fn"]

    _compare_combined(build, 30, 1e-6, lean=True)
    assert holder["fn"].mode == "compiled"
