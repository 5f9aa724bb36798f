"""The residual actor (issue 14, ``PPOConfig.residual``): the displacement law's command plus
a bounded learned correction, on the link fields or the link readout's estimate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from resform.control.classical import DisplacementController
from resform.learning.networks import Actor, displacement_action
from resform.simulation.core import SimParams, reset
from resform.simulation.observation import policy_observation
from resform.simulation.scenario import load_scenario


def _zero_correction(actor: Actor) -> None:
    last = actor.net.trunk[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()


def test_with_no_correction_a_linked_follower_commands_the_displacement_law():
    """Known answer: the trunk's output zeroed, a linked follower's action is exactly the
    classical displacement controller's on the same measurements (whose leader
    acceleration, which o1 does not carry, is set to zero)."""
    scen = load_scenario("circle-no-attack")
    params = SimParams.from_scenario(scen)
    out = reset(params, 4, torch.Generator().manual_seed(0))
    meas = out.meas._replace(leader_acc=torch.zeros_like(out.meas.leader_acc))
    obs = policy_observation(meas, dual_mode=True)
    assert bool(meas.link_up.all())
    actor = Actor("gat", scen.n_max, 32, normalize=True, residual=0.3,
                  tau=scen.dynamics.tau, v_max=scen.dynamics.v_max)
    _zero_correction(actor)
    with torch.no_grad():
        got = actor(obs.self_obs, obs.nbr_obs, obs.nbr_mask)
    torch.testing.assert_close(got, DisplacementController(scen)(meas))


def test_with_the_leader_acceleration_the_law_is_the_classical_one_exactly():
    """Known answer (``leader_acc``): the trunk's output zeroed, a linked follower's action
    is the classical displacement controller's on the true measurements, its leader
    acceleration feed-forward included; without the columns it is not (the circle turns)."""
    from resform.simulation import memory

    scen = load_scenario("circle-no-attack")
    params = SimParams.from_scenario(scen)
    out = reset(params, 4, torch.Generator().manual_seed(0))
    meas = out.meas
    assert bool(meas.link_up.all()) and float(meas.leader_acc.abs().max()) > 0.1
    mem = memory.update(None, meas, scen.dt)
    obs = policy_observation(meas, dual_mode=True)
    x = memory.with_memory(obs.self_obs, mem, meas.offsets, memory.acceleration(mem, meas))
    actor = Actor("gat", scen.n_max, 32, normalize=True, residual=0.02, fuse="estimate",
                  memory=True, memory_fuse="gate", leader_acc=True,
                  tau=scen.dynamics.tau, v_max=scen.dynamics.v_max)
    _zero_correction(actor)
    with torch.no_grad():
        got = actor(x, obs.nbr_obs, obs.nbr_mask)
    want = DisplacementController(scen)(meas)
    torch.testing.assert_close(got, want)
    with torch.no_grad():
        blind = displacement_action(x[..., 0:3], x[..., 3:9], actor.law)
    assert float((blind - want).abs().max()) > 0.01


def test_the_correction_is_bounded_and_the_action_stays_in_range():
    torch.manual_seed(0)
    actor = Actor("flatten", 3, 16, residual=0.25)
    with torch.no_grad():
        actor.net.trunk[-1].bias.fill_(100.0)  # saturate the correction
        x = torch.randn(64, 10) * 3
        nbr, mask = torch.randn(64, 3, 6), torch.rand(64, 3) > 0.5
        base = displacement_action(x[:, 0:3], x[:, 3:9], actor.law)
        got = actor(x, nbr, mask)
    torch.testing.assert_close(got, (base + 0.25).clamp(-1.0, 1.0))
    assert float(got.abs().max()) <= 1.0


def test_a_jammed_follower_acts_on_the_estimate_in_raw_units():
    """With ``estimate`` and the normaliser on, the law reads the readout's estimate turned
    back into metres and m/s on a jammed row with a neighbour, the observed fields on a
    linked row, and the blanked fields on a jammed row with no neighbour."""
    torch.manual_seed(1)
    actor = Actor("gat", 2, 16, normalize=True, fuse="estimate", residual=0.3)
    norm = actor.net.norm_self
    with torch.no_grad():
        norm.mean.copy_(torch.linspace(-1.0, 1.0, 10))
        norm.var.copy_(torch.linspace(0.5, 4.0, 10))
        readout = actor.net.link_readout
        readout.weight.zero_()
        readout.bias.copy_(torch.arange(6, dtype=torch.float32) / 10)
    x = torch.randn(3, 10)
    x[0, 9], x[1, 9], x[2, 9] = 1.0, 0.0, 0.0
    x[1:, 3:9] = 0.0
    nbr = torch.randn(3, 2, 6)
    mask = torch.tensor([[False, False], [True, False], [False, False]])
    with torch.no_grad():
        _, fields = actor.net(x, nbr, mask, with_link=True)
    expected = readout.bias * torch.sqrt(norm.var[3:9] + 1e-6) + norm.mean[3:9]
    torch.testing.assert_close(fields[0], x[0, 3:9])
    torch.testing.assert_close(fields[1], expected)
    torch.testing.assert_close(fields[2], torch.zeros(6))


def test_a_residual_policy_trains_saves_loads_and_exports(tmp_path):
    """Through the whole pipeline: the law's constants travel with the weights (``law``
    buffer), ``load_actor`` rebuilds the residual actor from the metadata, and the ONNX
    export matches torch."""
    pytest.importorskip("onnxruntime")
    from resform.deployment.export import export_onnx
    from resform.deployment.policy import OnnxPolicy
    from resform.learning.config import PPOConfig
    from resform.learning.policies import load_actor
    from resform.learning.ppo import train_ppo

    cfg = PPOConfig(scenario="circle", encoder="gat", fuse="estimate", aux_coef=1.0,
                    residual=0.3, total_steps=96, n_envs=2, horizon=8, sim="eager",
                    batch_size=32, epochs=1, hidden=16, seed=0)
    run = tmp_path / "run"
    train_ppo(cfg, run, progress=False)
    actor, meta = load_actor(run)
    assert meta["residual"] == "0.3" and actor.residual == 0.3
    scen = load_scenario("circle")
    torch.testing.assert_close(actor.law, torch.tensor([scen.dynamics.tau,
                                                         scen.dynamics.v_max, 6.0, 0.5]))
    pol = OnnxPolicy(export_onnx(run, tmp_path / "p.onnx"))
    x = torch.randn(5, 10)
    x[:, 9] = (x[:, 9] > 0).float()
    nbr, mask = torch.randn(5, pol.n_max, 6), torch.rand(5, pol.n_max) > 0.5
    with torch.no_grad():
        ref = actor(x, nbr, mask).numpy()
    np.testing.assert_allclose(pol(x.numpy(), nbr.numpy(), mask.numpy()), ref, atol=1e-5)


@pytest.mark.parametrize("law", ["displacement", "reference"])
def test_with_no_correction_the_laws_hold_the_unattacked_circle(law):
    """Known answer in closed loop: the trunk's output zeroed, the residual actor with the
    leader acceleration (its feed-forward) flies the unattacked Circle within a few cm, by
    either law (the classical displacement controller holds 0.02 m there)."""
    from resform.evaluation.rollout import run_episodes
    from resform.learning.policies import PolicyController

    scen = load_scenario("circle-no-attack").with_(episode_steps=500)
    actor = Actor("gat", scen.n_max, 16, normalize=True, residual=0.02, fuse="estimate",
                  memory=True, memory_fuse="gate", leader_acc=True, residual_law=law,
                  tau=scen.dynamics.tau, v_max=scen.dynamics.v_max)
    _zero_correction(actor)
    actor.eval()
    ctl = PolicyController(actor, "law", dt=scen.dt, memory_source="relay")
    s = run_episodes(scen, ctl, "law", episodes=2, seed=0).summary()
    assert s["formation_error"] < 0.05 and s["collision_rate"] == 0.0


def test_the_reference_law_is_critically_damped_and_commands_an_absolute_velocity():
    """Known answer: on the slot with the leader's velocity the command is the leader's
    velocity plus tau a_1; a slot error e adds -e / (4 tau); the ego velocity does not
    enter (exploration noise on it does not integrate)."""
    from resform.learning.networks import reference_action

    law = torch.tensor([0.1, 3.0, 6.0, 0.5])
    v1, a1 = torch.tensor([0.6, -0.3, 0.0]), torch.tensor([0.0, 1.0, 0.0])
    e = torch.tensor([0.2, 0.0, -0.1])
    for ego in (v1, torch.tensor([2.0, 2.0, 2.0])):
        got = reference_action(ego, torch.cat([e, v1]), law, a1)
        want = (v1 + 0.1 * a1 - e / 0.4) / 3.0
        torch.testing.assert_close(got, torch.cat([want, torch.zeros(1)]))
    with pytest.raises(ValueError, match="residual_law"):
        Actor("flatten", 3, 16, residual=0.1, residual_law="bogus")


def _relay_reference_actor(scen, **kw) -> Actor:  # noqa: ANN001
    actor = Actor("gat", scen.n_max, 16, normalize=True, residual=0.02, fuse="estimate",
                  memory=True, memory_fuse="gate", leader_acc=True, residual_law="reference",
                  tau=scen.dynamics.tau, v_max=scen.dynamics.v_max, **kw)
    _zero_correction(actor)
    return actor.eval()


def test_law_refresh_with_no_correction_is_the_classical_law_at_every_step():
    """Known answer (``PPOConfig.law_refresh``): the correction zeroed, a decision every 5
    steps, the refreshed controller commands at every step the law on that step's
    measurements, so it flies the unattacked Circle exactly as ``relay-reference`` does;
    held for the 5 steps instead, the same law is several times less precise."""
    from resform.control.classical import RelayReferenceController
    from resform.evaluation.rollout import run_episodes
    from resform.learning.policies import PolicyController

    scen = load_scenario("circle-no-attack").with_(episode_steps=300)
    ref = run_episodes(scen, RelayReferenceController(scen), "ref", episodes=2).summary()
    errs = {}
    for refresh in (True, False):
        ctl = PolicyController(_relay_reference_actor(scen), "law", decision_period=5,
                               dt=scen.dt, memory_source="relay", law_refresh=refresh)
        errs[refresh] = run_episodes(scen, ctl, "law", episodes=2).summary()["formation_error"]
    assert abs(errs[True] - ref["formation_error"]) < 1e-4, (errs, ref["formation_error"])
    assert errs[False] > 3 * errs[True], errs


def test_law_on_observation_reads_the_link_then_the_memory():
    """The refreshed law's leader data: o1's link fields on a linked row, the memory's on
    a jammed row, with a sample or without one (then the memory columns are what the
    memory source gives a follower with no sample: zeros, or -p*_1i with relay-law)."""
    from resform.learning.networks import reference_action

    scen = load_scenario("circle-no-attack")
    actor = _relay_reference_actor(scen)
    x = torch.randn(3, 20)
    x[:, 9] = torch.tensor([1.0, 0.0, 0.0])
    x[1:, 3:9] = 0.0
    x[:, 16] = torch.tensor([0.0, 0.3, 1.0])  # age feature: fresh, remembered, none
    with torch.no_grad():
        got = actor.law_on_observation(x)
    fields = torch.stack([x[0, 3:9], x[1, 10:16], x[2, 10:16]])
    want = reference_action(x[:, 0:3], fields, actor.law, x[:, 17:20])
    torch.testing.assert_close(got, want)
    with pytest.raises(ValueError, match="residual"):
        Actor("flatten", 3, 16).law_on_observation(x[:, :10])


def test_law_refresh_trains_and_travels_to_evaluation_and_flight(tmp_path):
    """``law_refresh`` is checked (it needs a residual), recorded in ``meta.json`` and the
    ONNX metadata, taken up by the evaluation controller, and refused by the flight runtime
    with ``hold_ticks > 1`` (where only the whole policy's every-tick run refreshes it)."""
    pytest.importorskip("onnxruntime")
    from dataclasses import replace

    from pydantic import ValidationError

    from resform.deployment.errors import FlightError
    from resform.deployment.export import export_onnx, onnx_metadata
    from resform.deployment.flight_config import load_flight_config
    from resform.deployment.formation import FormationController
    from resform.deployment.policy import OnnxPolicy
    from resform.learning.config import PPOConfig
    from resform.learning.policies import load_policy_controller
    from resform.learning.ppo import train_ppo

    with pytest.raises(ValidationError, match="law_refresh"):
        PPOConfig(scenario="circle", law_refresh=True)
    cfg = PPOConfig(scenario="circle", encoder="gat", fuse="estimate", aux_coef=1.0,
                    memory=True, memory_fuse="gate", memory_source="relay", leader_acc=True,
                    residual=0.02, residual_law="reference", law_refresh=True,
                    total_steps=96, n_envs=2, horizon=8, sim="eager", batch_size=32,
                    epochs=1, hidden=16, seed=0)
    run = tmp_path / "run"
    train_ppo(cfg, run, progress=False)
    ctl = load_policy_controller("mine", load_scenario("circle"), run)
    assert ctl.law_refresh and ctl.decision_period == 5
    path = export_onnx(run, tmp_path / "p.onnx")
    assert onnx_metadata(path)["law_refresh"] == "1"
    flight = load_flight_config("paper_flight")
    FormationController(flight, OnnxPolicy(path))  # hold_ticks = 1: the policy every tick
    held = flight.with_(policy=replace(flight.policy, hold_ticks=2))
    with pytest.raises(FlightError, match="hold_ticks"):
        FormationController(held, OnnxPolicy(path))


def test_residual_source_memory_puts_the_law_on_the_relayed_memory():
    """Known answer (``residual_source = "memory"``): the correction zeroed, the action is
    the law on o1's own leader data (:meth:`Actor.law_on_observation`: the link's, else the
    memory's), whatever the link readout estimates; it needs the memory."""
    from pydantic import ValidationError

    from resform.learning.config import PPOConfig

    scen = load_scenario("circle-no-attack")
    actor = _relay_reference_actor(scen, residual_source="memory")
    with torch.no_grad():
        actor.net.link_readout.bias.fill_(5.0)  # a wild estimate the law must not read
    x = torch.randn(4, 20)
    x[:, 9] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    x[1:, 3:9] = 0.0
    x[:, 16] = torch.tensor([0.0, 0.2, 0.6, 1.0])
    nbr, mask = torch.randn(4, scen.n_max, 6), torch.ones(4, scen.n_max, dtype=torch.bool)
    with torch.no_grad():
        torch.testing.assert_close(actor(x, nbr, mask), actor.law_on_observation(x))
        estimated = _relay_reference_actor(scen)
        estimated.net.link_readout.bias.fill_(5.0)
        assert float((estimated(x, nbr, mask) - actor(x, nbr, mask)).abs().max()) > 0.01
    with pytest.raises(ValueError, match="memory"):
        Actor("gat", 3, 16, residual=0.1, residual_source="memory")
    with pytest.raises(ValidationError, match="residual_source"):
        PPOConfig(scenario="circle", residual=0.02, residual_source="memory")


def _stepwise_gap(scen, ctl, ref, steps: int) -> float:  # noqa: ANN001
    """Largest |action difference| between ``ctl`` and ``ref`` over ``steps`` steps of
    ``scen`` (4 episodes, seed 500), the simulator driven by ``ref``'s actions."""
    from resform.simulation.core import Simulator

    sim = Simulator(scen, seed=500)
    out = sim.reset(4)
    gap = 0.0
    for _ in range(steps):
        a, b = ref(out.meas, out.obs), ctl(out.meas, out.obs)
        gap = max(gap, float((a - b).abs().max()))
        out = sim.step(out.state, a)
    return gap


@pytest.mark.parametrize("name", ["val-04", "val-07"])
def test_relay_law_with_no_correction_is_relay_reference_at_every_step(name):
    """Known answer (``memory_source = "relay-law"``): the correction zeroed, the residual
    actor on the relayed memory with its law refreshed commands exactly what
    ``relay-reference`` commands, step by step, on a square path under Bernoulli link loss
    (val-04: the relayed acceleration's tangential part) and under a moving whole-swarm
    jammer that catches followers before any sample (val-07: the blanked link's pull
    towards the offset). With ``memory_source = "relay"`` it does not."""
    from resform.control.classical import RelayReferenceController
    from resform.learning.policies import PolicyController

    scen = load_scenario(name)
    gaps = {}
    for source in ("relay-law", "relay"):
        actor = _relay_reference_actor(scen, residual_source="memory")
        ctl = PolicyController(actor, "law", decision_period=5, dt=scen.dt,
                               memory_source=source, law_refresh=True)
        gaps[source] = _stepwise_gap(scen, ctl, RelayReferenceController(scen), 150)
    assert gaps["relay-law"] < 1e-5, gaps
    assert gaps["relay"] > 1e-2, gaps


def test_relay_sensed_law_with_no_correction_is_relay_sensed_under_a_spoofer():
    """Known answer (``memory_source = "relay-sensed-law"``): on the spoofed grid (val-05,
    the spoofer over every follower from the spawn) the zeroed residual actor commands
    exactly what ``relay-sensed`` commands, step by step; on ``relay-law`` it flies the
    forged link and does not."""
    from resform.control.classical import CLASSICAL
    from resform.learning.policies import PolicyController

    scen = load_scenario("val-05")
    gaps = {}
    for source in ("relay-sensed-law", "relay-law"):
        actor = _relay_reference_actor(scen, residual_source="memory")
        ctl = PolicyController(actor, "law", decision_period=5, dt=scen.dt,
                               memory_source=source, law_refresh=True)
        gaps[source] = _stepwise_gap(scen, ctl, CLASSICAL["relay-sensed"](scen), 150)
    assert gaps["relay-sensed-law"] < 1e-5, gaps
    assert gaps["relay-law"] > 1e-2, gaps
    # the policy on relay-sensed-law raises relay-sensed's spoofing flags, step by step
    from resform.simulation.core import Simulator

    ref = CLASSICAL["relay-sensed"](scen)
    ctl = PolicyController(_relay_reference_actor(scen, residual_source="memory"), "law",
                           dt=scen.dt, memory_source="relay-sensed-law")
    assert not hasattr(PolicyController(ctl.actor, "l", dt=scen.dt,
                                        memory_source="relay-law"), "suspected")
    sim = Simulator(scen, seed=500)
    out, flagged = sim.reset(4), 0
    for _ in range(60):
        a = ref(out.meas, out.obs)
        ctl(out.meas, out.obs)
        assert torch.equal(ctl.suspected, ref.suspected)
        flagged += int(ref.suspected.sum())
        out = sim.step(out.state, a)
    assert flagged > 0


def test_a_correction_gated_to_jammed_followers_leaves_linked_ones_the_law():
    """``correction = "jammed"``: with a large learned correction, a linked row commands the
    law alone and a jammed row the law plus the correction (by at most ``residual``); it
    needs a residual."""
    from pydantic import ValidationError

    from resform.learning.config import PPOConfig

    scen = load_scenario("circle-no-attack")
    actor = _relay_reference_actor(scen, residual_source="memory", correction="jammed")
    with torch.no_grad():
        actor.net.trunk[-1].bias.fill_(3.0)
    x = torch.randn(4, 20) * 0.1
    x[:, 9] = torch.tensor([1.0, 1.0, 0.0, 0.0])
    nbr, mask = torch.randn(4, scen.n_max, 6), torch.ones(4, scen.n_max, dtype=torch.bool)
    with torch.no_grad():
        diff = actor(x, nbr, mask) - actor.law_on_observation(x)
    assert float(diff[:2].abs().max()) == 0.0
    assert float(diff[2:, :3].abs().min()) > 0.019 and float(diff.abs().max()) <= 0.02 + 1e-6
    with pytest.raises(ValueError, match="correction"):
        Actor("flatten", 3, 16, residual=0.1, correction="bogus")
    with pytest.raises(ValidationError, match="correction"):
        PPOConfig(scenario="circle", correction="jammed")


def test_a_stale_gated_correction_grows_with_the_estimates_age():
    """``correction = "stale"``: with a large learned correction, a linked row and a jammed
    row on a fresh estimate (age 0) command the law alone; at half of ``correction_age``
    the correction is part of its bound (the gate follows the age feature); from
    ``correction_age`` on, and with no sample yet (feature 1), the whole of it, as
    ``"jammed"``. It needs the memory and a residual; the age is saved with the weights."""
    from pydantic import ValidationError

    from resform.learning.config import PPOConfig
    from resform.learning.networks import MEMORY_AGE
    from resform.simulation.memory import AGE_SCALE

    scen = load_scenario("circle-no-attack")
    stale = _relay_reference_actor(scen, residual_source="memory", correction="stale",
                                   correction_age=1.0)
    jammed = _relay_reference_actor(scen, residual_source="memory", correction="jammed")
    jammed.load_state_dict(stale.state_dict())
    with torch.no_grad():
        stale.net.trunk[-1].bias.fill_(3.0)
        jammed.net.trunk[-1].bias.fill_(3.0)
    ages = [0.0, 0.0, 0.5, 1.0, 4.0]
    x = torch.randn(6, 20) * 0.1
    x[:, 9] = torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # row 0 linked
    x[:5, MEMORY_AGE] = torch.tensor([a / (a + AGE_SCALE) for a in ages])
    x[5, MEMORY_AGE] = 1.0  # no sample yet
    nbr, mask = torch.randn(6, scen.n_max, 6), torch.ones(6, scen.n_max, dtype=torch.bool)
    with torch.no_grad():
        law = stale.law_on_observation(x)
        d_stale, d_jam = stale(x, nbr, mask) - law, jammed(x, nbr, mask) - law
    assert float(d_stale[:2].abs().max()) == 0.0  # linked; jammed on a fresh estimate
    assert float(d_jam[1].abs().min()) > 0.019  # "jammed" corrects the fresh one too
    ratio = float(d_stale[2, 0] / d_jam[2, 0])
    full = 1.0 / (1.0 + AGE_SCALE)
    assert ratio == pytest.approx((0.5 / 5.5) / full, rel=1e-4) and 0.4 < ratio < 0.6
    torch.testing.assert_close(d_stale[3:], d_jam[3:])
    with pytest.raises(ValueError, match="memory"):
        Actor("flatten", 3, 16, residual=0.1, correction="stale")
    with pytest.raises(ValidationError, match="memory"):
        PPOConfig(scenario="circle", residual=0.02, correction="stale")
    with pytest.raises(ValidationError, match="correction_age"):
        PPOConfig(scenario="circle", correction_age=0.0)


def test_a_law_per_scenario_flies_relay_reference_on_the_quadrotor():
    """Known answer (``law_per_scenario``): an actor saved with the point mass's law
    (tau 0.1 s, a pool's first member), its correction zeroed, given the quadrotor's own
    constants (``1 / k_vel``) commands exactly what ``relay-reference`` commands on the
    rigid body with the loop's own critical gains, step by step; on its saved constants it
    does not. (The package's ``relay-reference`` now flies stiffer gains there,
    ``classical.QUADROTOR_GAIN_FACTOR``; the learned law part does not.)"""
    from dataclasses import replace

    from resform.control.classical import RelayReferenceController
    from resform.control.laws import critical_gains
    from resform.learning.networks import law_constants
    from resform.learning.policies import PolicyController
    from resform.simulation.core import velocity_time_constant

    base = load_scenario("val-04")
    scen = base.with_(dynamics=replace(base.dynamics, model="quadrotor", preset="crazyflie"))
    tau = velocity_time_constant(scen)
    assert tau > 3 * base.dynamics.tau
    gaps = {}
    for own in (True, False):
        actor = _relay_reference_actor(base, residual_source="memory")
        law = law_constants(tau, scen.dynamics.v_max) if own else None
        ctl = PolicyController(actor, "law", decision_period=5, dt=scen.dt,
                               memory_source="relay-law", law_refresh=True, law=law)
        gaps[own] = _stepwise_gap(scen, ctl,
                                  RelayReferenceController(scen, *critical_gains(tau)), 60)
    assert gaps[True] < 1e-5, gaps
    assert gaps[False] > 1e-2, gaps


def test_law_constants_per_row_equal_each_rows_own_law():
    """``Actor(..., law)`` with ``[B, 4]`` constants: each row the action it gets alone with
    its own ``[4]``; ``None`` is the saved ``law`` buffer."""
    from resform.learning.networks import law_constants

    scen = load_scenario("circle-no-attack")
    actor = _relay_reference_actor(scen, residual_source="memory", correction="jammed")
    with torch.no_grad():
        actor.net.trunk[-1].bias.fill_(0.3)
    x = torch.randn(3, 20) * 0.3
    x[:, 9] = torch.tensor([1.0, 0.0, 0.0])
    nbr, mask = torch.randn(3, scen.n_max, 6), torch.ones(3, scen.n_max, dtype=torch.bool)
    laws = torch.stack([law_constants(t, v) for t, v in ((0.1, 3.0), (0.5, 3.0), (0.3, 1.5))])
    with torch.no_grad():
        rows = actor(x, nbr, mask, laws)
        for i in range(3):
            torch.testing.assert_close(rows[i], actor(x[i:i + 1], nbr[i:i + 1], mask[i:i + 1],
                                                      laws[i])[0])
        torch.testing.assert_close(actor(x, nbr, mask), actor(x, nbr, mask, actor.law))
        same = actor(x, nbr, mask, laws[0])
    assert float((rows[1:] - same[1:]).abs().max()) > 1e-3  # the constants matter


def test_a_law_per_scenario_policy_trains_on_each_members_law_and_flies_control_law_tau(
        tmp_path):
    """``law_per_scenario`` through the pipeline: the trainer's law is the active pool
    member's (a quadrotor member's ``1 / k_vel``), the evaluation controller takes its
    scenario's, and the ONNX export has a ``law`` input that the flight runtime fills from
    ``control.law_tau``, matching torch on the same constants."""
    pytest.importorskip("onnxruntime")
    from dataclasses import replace

    from pydantic import ValidationError

    from resform.deployment.export import export_onnx, onnx_metadata
    from resform.deployment.flight_config import load_flight_config
    from resform.deployment.policy import OnnxPolicy, load_flight_policy
    from resform.learning.config import PPOConfig
    from resform.learning.networks import law_constants
    from resform.learning.policies import load_actor, load_policy_controller
    from resform.learning.ppo import build_trainer, train_ppo
    from resform.simulation.core import velocity_time_constant

    pool = tmp_path / "pool.toml"
    pool.write_text('name = "pool"\nmembers = ["circle", "dr-02"]\n')  # dr-02: a Tello
    quad = "dr-02"
    kw = dict(scenario=str(pool), encoder="gat", fuse="estimate", aux_coef=1.0, memory=True,
              memory_source="relay-law", leader_acc=True, residual=0.02,
              residual_law="reference", residual_source="memory", law_refresh=True,
              correction="jammed", law_per_scenario=True, total_steps=192, n_envs=2,
              horizon=8, sim="eager", batch_size=32, epochs=1, hidden=16, seed=0)
    tr = build_trainer(PPOConfig(**kw))
    seen = []
    for u in range(2):
        tr.update = u
        tr._activate(u % len(tr.pool))
        seen.append(float(tr.law_constants()[0]))
    assert seen[0] == pytest.approx(0.1) and seen[1] == pytest.approx(1.0 / 1.8)
    run = tmp_path / "run"
    train_ppo(PPOConfig(**kw), run, progress=False)
    actor, meta = load_actor(run)
    assert meta["law_per_scenario"] == "1"
    ctl = load_policy_controller("p", load_scenario(quad), run)
    assert ctl.law is not None and float(ctl.law[0]) == pytest.approx(
        velocity_time_constant(load_scenario(quad)))
    assert load_policy_controller("p", load_scenario("circle"), run).law[0] == pytest.approx(0.1)

    path = export_onnx(run, tmp_path / "p.onnx")
    assert onnx_metadata(path)["law_input"] == "1"
    cfg = load_flight_config("paper_flight")
    cfg = cfg.with_(control=replace(cfg.control, law_tau=0.25),
                    policy=replace(cfg.policy, source=str(path)))
    pol = load_flight_policy(cfg)
    assert isinstance(pol, OnnxPolicy) and pol.law is not None and pol.law[0] == 0.25
    x = torch.randn(5, 20) * 0.3
    x[:, 9] = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0])
    x[:, 16] = torch.rand(5)
    nbr, mask = torch.randn(5, pol.n_max, 6), torch.rand(5, pol.n_max) > 0.5
    with torch.no_grad():
        ref = actor(x, nbr, mask, law_constants(0.25, pol.v_max)).numpy()
        saved = actor(x, nbr, mask).numpy()
    got = pol(x.numpy(), nbr.numpy(), mask.numpy())
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert np.abs(got - saved).max() > 1e-3
    with pytest.raises(ValidationError, match="law_per_scenario"):
        PPOConfig(scenario="circle", law_per_scenario=True)


def test_residual_noise_explores_in_the_correction_s_units():
    """``residual_noise``: the trainer's exploration std is ``residual`` times the one it
    has without (the same schedule and cap), and the rollout's actions spread that much
    about the mean; it needs a residual."""
    from pydantic import ValidationError

    from resform.learning.config import PPOConfig
    from resform.learning.ppo import build_trainer

    kw = dict(scenario="circle", encoder="gat", fuse="estimate", aux_coef=1.0, residual=0.02,
              total_steps=96, n_envs=2, horizon=8, sim="eager", batch_size=32, epochs=1,
              hidden=16, seed=0, std_final=0.05, normalize=False)  # the rollout's mean
    plain = build_trainer(PPOConfig(**kw))
    scaled = build_trainer(PPOConfig(**kw, residual_noise=True))
    torch.testing.assert_close(scaled.exploration_log_std().exp(),
                               0.02 * plain.exploration_log_std().exp())
    buf = scaled.collect()
    obs = (buf["self_obs"], buf["nbr_obs"], buf["nbr_mask"])
    with torch.no_grad():
        mean = scaled.actor(*obs)
    spread = float((buf["action"] - mean).std())
    expected = float(scaled.exploration_log_std().detach().exp().mean())
    assert 0.7 * expected < spread < 1.3 * expected
    with pytest.raises(ValidationError, match="residual_noise"):
        PPOConfig(scenario="circle", residual_noise=True)


def test_ahead_gat_dr_keeps_its_correction_and_predicts_its_law_through_a_delay():
    """``ahead-gat-dr`` (the shipped general policy on ``relay-ahead``'s law): with no
    delay it is ``gat-dr`` to float rounding; with a 5-step measurement delay on the
    paper's Circle it removes most of what the delay costs ``gat-dr`` (the robustness
    cell: 0.0835 against 0.0072 m); a policy that does not fly ``relay-sensed``'s law is
    refused by name."""
    from resform.evaluation.controllers import UnknownControllerError, make_controller
    from resform.evaluation.rollout import run_episodes
    from resform.learning.policies import shipped_policy_names
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    if "gat-dr" not in shipped_policy_names():
        pytest.skip("the shipped policy gat-dr is not installed")
    plain = load_scenario("circle")
    raw = _to_dict(plain)
    raw["sensing"] = {"delay": 5}
    raw["episode_steps"] = 300
    delayed = validate_scenario_dict(raw, name="circle-delayed")
    ef = {}
    for name in ("gat-dr", "ahead-gat-dr"):
        ef[name] = run_episodes(delayed, make_controller(name, delayed), name, 2,
                                seed=0).summary()["formation_error"]
    assert ef["ahead-gat-dr"] < ef["gat-dr"] / 3, ef
    from resform.simulation.core import Simulator

    a, b = make_controller("gat-dr", plain), make_controller("ahead-gat-dr", plain)
    sim = Simulator(plain, seed=3)
    out = sim.reset(2)
    for _ in range(120):
        act = a(out.meas, out.obs)
        torch.testing.assert_close(b(out.meas, out.obs), act, atol=1e-5, rtol=0)
        out = sim.step(out.state, act)
    with pytest.raises(UnknownControllerError, match="does not fly relay-sensed's law"):
        make_controller("ahead-gat-relay", plain)


@pytest.mark.parametrize("name", ["circle", "val-04"])
def test_ahead_on_a_zeroed_relay_sensed_law_policy_is_relay_ahead_at_every_step(name):
    """Known answer for the swap's premise, with a delay and jamming: the zeroed residual
    actor on ``relay-sensed-law`` is ``relay-sensed``'s law, so ``AheadController`` over it
    (its action minus ``relay-sensed``'s command plus ``relay-ahead``'s) commands what
    ``relay-ahead`` commands, step by step, under a 3 + 1 step delay: on the paper's
    Circle (F2 jammed) and on val-04 (a square path under Bernoulli link loss). Were the
    policy's internal law not ``relay-sensed``'s, the difference would not cancel."""
    from resform.control.classical import AheadController, RelayAheadController
    from resform.learning.policies import PolicyController
    from resform.simulation.scenario import _to_dict, validate_scenario_dict

    raw = _to_dict(load_scenario(name))
    raw["sensing"] = {**raw.get("sensing", {}), "delay": 3}
    raw["actuation"] = {**raw.get("actuation", {}), "delay": 1}
    scen = validate_scenario_dict(raw, name=f"{name}-delayed")
    ctl = PolicyController(_relay_reference_actor(scen, residual_source="memory"), "law",
                           decision_period=5, dt=scen.dt, memory_source="relay-sensed-law",
                           law_refresh=True)
    gap = _stepwise_gap(scen, AheadController(ctl, scen), RelayAheadController(scen), 150)
    assert gap < 1e-5, gap
