"""The rigid-body model inside the simulator (``dynamics.model = "quadrotor"``): the state it
carries, what the leader and the followers do with it, and the classical controllers on it.
(The model itself, alone: ``tests/test_quadrotor.py``.)"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from resform.control.classical import DisplacementController
from resform.simulation import quadrotor
from resform.simulation.core import (
    BODY_DIM,
    SimParams,
    make_step_fn,
    quadrotor_params,
    reset,
    step,
    velocity_time_constant,
)
from resform.simulation.scenario import load_scenario


def _quad(mission: str = "circle-no-attack", preset: str = "tello", steps: int = 200):
    base = load_scenario(mission)
    return base.with_(episode_steps=steps,
                      dynamics=dataclasses.replace(base.dynamics, model="quadrotor",
                                                   preset=preset))


def test_reset_is_level_at_hover_and_point_mass_carries_no_body():
    scen = _quad()
    p = SimParams.from_scenario(scen)
    out = reset(p, 3, torch.Generator().manual_seed(0))
    body = out.state.body
    assert body.shape == (3, scen.n_agents, BODY_DIM)
    torch.testing.assert_close(body[..., 0:4], torch.tensor([1.0, 0, 0, 0]).expand(3, 7, 4))
    torch.testing.assert_close(body[..., 7], torch.full((3, 7), p.quad.hover_thrust))
    pm = SimParams.from_scenario(load_scenario("circle"))
    assert pm.quad is None
    assert reset(pm, 3, torch.Generator().manual_seed(0)).state.body.shape == (3, 7, 0)


def test_the_acceleration_limit_is_what_the_airframe_reaches():
    qp = quadrotor_params(_quad(preset="tello"))
    assert qp.accel_max == pytest.approx(quadrotor.feasible_accel(quadrotor.preset("tello")))
    assert qp.accel_max < load_scenario("circle").dynamics.accel_max  # 8 m/s^2 is not
    assert velocity_time_constant(_quad()) == pytest.approx(1.0 / qp.k_vel)
    assert velocity_time_constant(load_scenario("circle")) == 0.1


def test_hold_still_stays_still_and_the_leader_tracks_its_circle():
    """Zero commands from the slots: the followers hover in place; the leader's own law
    through the rigid body keeps it on its circle (it lags a point mass, but stays)."""
    scen = _quad(steps=400)
    p = SimParams.from_scenario(scen)
    out = reset(p, 2, torch.Generator().manual_seed(1))
    start = out.state.pos[:, 1:].clone()
    lead_err = []
    for _ in range(400):
        out = step(p, out.state, torch.zeros(2, scen.n_followers, 4))
        lead_err.append(out.metrics["leader_error"])
    drift = torch.linalg.vector_norm(out.state.pos[:, 1:] - start, dim=-1)
    assert drift.max() < 1e-3
    tilt = quadrotor.tilt_of(out.state.body[:, 0, 0:4])
    assert (tilt > 0.05).all()  # the circling leader leans into the turn
    late = torch.stack(lead_err[200:])
    assert late.max() < 0.3, late.max()
    assert torch.isfinite(out.state.body).all()


def test_yaw_follows_the_yaw_rate_command():
    scen = _quad(steps=60)
    p = SimParams.from_scenario(scen)
    out = reset(p, 1, torch.Generator().manual_seed(0))
    act = torch.zeros(1, scen.n_followers, 4)
    act[..., 3] = 0.5  # 0.5 x yaw_rate_max = 0.75 rad/s
    for _ in range(50):  # 1 s
        out = step(p, out.state, act)
    rate = 0.5 * scen.dynamics.yaw_rate_max
    yaw = out.state.yaw[0, 1:]
    assert torch.allclose(yaw, torch.full_like(yaw, rate * 1.0), atol=0.15), yaw
    assert abs(float(out.state.yaw[0, 0])) < 0.02  # the leader holds its heading setpoint


def test_a_velocity_command_is_reached_through_the_cascade():
    scen = _quad(steps=200)
    p = SimParams.from_scenario(scen)
    out = reset(p, 1, torch.Generator().manual_seed(0))
    act = torch.zeros(1, scen.n_followers, 4)
    act[..., 0] = 1.0 / scen.dynamics.v_max  # 1 m/s east
    vx = []
    for _ in range(150):  # 3 s
        out = step(p, out.state, act)
        vx.append(float(out.state.vel[0, 1, 0]))
    assert vx[4] < 0.2  # no jump: the attitude has to turn first
    assert vx[-1] == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("preset", ["tello", "crazyflie"])
def test_displacement_keeps_formation_without_attack(preset):
    """The displacement law, told the rigid body's velocity-loop time constant, holds the
    formation on the unattacked circle: worse than on the point mass (the attitude lag),
    but bounded and without blowing up."""
    from resform.evaluation.rollout import run_episodes

    scen = _quad(steps=500, preset=preset)
    roll = run_episodes(scen, DisplacementController(scen), "displacement", episodes=2, seed=0)
    err = roll.summary()["formation_error"]
    assert 0.02 < err < 1.0, err
    assert math.isfinite(float(roll.positions.max()))


def test_eager_fast_path_equals_the_reference_on_the_rigid_body():
    scen = _quad(steps=30)
    p = SimParams.from_scenario(scen)
    fn = make_step_fn(p, compiled=False, select="sort")
    gen = torch.Generator().manual_seed(3)
    a = reset(p, 2, gen).state
    b = a
    for _ in range(30):
        act = 2 * torch.rand(2, scen.n_followers, 4, generator=gen) - 1
        ra, rb_ = step(p, a, act), fn(p, b, act)
        a, b = ra.state, rb_.state
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
