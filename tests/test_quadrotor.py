"""The rigid-body quadrotor (``resform.simulation.quadrotor``) on toy cases with known answers.

One batched 10 s flight per preset (hover, a perturbed start, three unit steps, two
saturating commands: one drone each) is shared by the hover, step-response and limit tests;
the step responses are compared with the table in ``docs/dynamics.md`` (written by
``scripts/quadrotor_step_response.py``). Energy: free fall and torque-free spinning with the
thrust off conserve what they should, drag only removes energy. Batching, float64, the
parameter checks, and ``torch.compile`` (skipped when ``RESFORM_SKIP_COMPILE=1`` or no C++
compiler; it compiles a one-sub-step variant, about 25 s cold on a 2-core CPU).
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from resform.simulation import quadrotor as quad

DT = 0.02
F64 = torch.float64
DOCS = Path(__file__).resolve().parents[1] / "docs" / "dynamics.md"
TABLE_MARKER = "<!-- quadrotor-step-table"

# The drones of the shared flight, one scenario each.
HOVER, PERTURBED, STEP_X, STEP_Z, STEP_YAW, SIDEWAYS, WILD, HEADING = range(8)
N_DRONES = 8
HOVER_POS = (1.0, -2.0, 3.0)
YAW0 = 0.3
# WILD's desired accelerations (m/s^2), one per second, far beyond every limit.
WILD_ACC = ((200.0, 0.0, 0.0), (-200.0, 0.0, 0.0), (0.0, 200.0, -50.0),
            (100.0, -100.0, 300.0), (-300.0, 0.0, -300.0))


def _t(values, dtype=F64) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype)


def _world_yaw_rate(state: quad.QuadState) -> torch.Tensor:
    return (quad.quat_to_rotmat(state.quat) @ state.omega.unsqueeze(-1))[..., 2, 0]


@pytest.fixture(scope="module", params=quad.PRESETS)
def flight(request) -> dict:
    """10 s at dt = 0.02 s of the eight drones of one preset, everything recorded per step.

    The velocity-commanded drones go through ``step(velocity_loop(...))``, which is
    ``step_velocity`` by definition; WILD's and HEADING's desired accelerations bypass the
    velocity loop (as the leader's tracking law does) to saturate thrust and tilt; HEADING
    starts 3 rad off its heading setpoint.
    """
    p = quad.preset(request.param)
    pos = torch.zeros(N_DRONES, 3, dtype=F64)
    pos[HOVER] = _t(HOVER_POS)
    state = quad.hover_state(p, pos, torch.full((N_DRONES,), YAW0, dtype=F64))
    quat, omega = state.quat.clone(), state.omega.clone()
    quat[PERTURBED] = quad.quat_from_euler(_t(math.radians(20.0)), _t(0.0), _t(YAW0))
    omega[PERTURBED] = _t([2.0, -2.0, 2.0])
    yaw_ref = state.yaw_ref.clone()
    yaw_ref[HEADING] = YAW0 + 3.0
    state = state._replace(quat=quat, omega=omega, yaw_ref=yaw_ref)
    v_cmd = torch.zeros(N_DRONES, 3, dtype=F64)
    v_cmd[STEP_X, 0] = 1.0
    v_cmd[STEP_Z, 2] = 1.0
    v_cmd[SIDEWAYS] = _t([100.0, 0.0, 0.0])
    yaw_rate = torch.zeros(N_DRONES, dtype=F64)
    yaw_rate[STEP_YAW] = 1.0
    yaw_rate[WILD] = 5.0  # beyond rate_max[2]
    rec = {k: [] for k in ("pos", "vel", "tilt", "thrust", "omega", "qnorm", "yaw",
                           "yaw_rate", "yaw_ref")}
    with torch.inference_mode():
        for i in range(500):
            acc = quad.velocity_loop(p, v_cmd, state.vel)
            acc[WILD] = _t(WILD_ACC[(i // 50) % len(WILD_ACC)])
            acc[HEADING] = _t([0.0, 200.0, 0.0])
            state = quad.step(p, state, acc, yaw_rate, DT)
            rec["pos"].append(state.pos)
            rec["vel"].append(state.vel)
            rec["tilt"].append(quad.tilt_of(state.quat))
            rec["thrust"].append(state.thrust)
            rec["omega"].append(state.omega)
            rec["qnorm"].append(torch.linalg.vector_norm(state.quat, dim=-1))
            rec["yaw"].append(quad.yaw_of(state.quat))
            rec["yaw_rate"].append(_world_yaw_rate(state))
            rec["yaw_ref"].append(state.yaw_ref)
    out = {k: torch.stack(v) for k, v in rec.items()}  # [T, N_DRONES, ...]
    out["t"] = DT * torch.arange(1, 501, dtype=F64)
    out["params"] = p
    out["final"] = state
    return out


# --- hover ---------------------------------------------------------------------------------

def test_hover_is_an_equilibrium(flight):
    """From hover_state with v_cmd = 0 for 10 s: no drift, level, thrust m g."""
    p = flight["params"]
    drift = torch.linalg.vector_norm(flight["pos"][:, HOVER] - _t(HOVER_POS), dim=-1)
    assert drift.max() < 1e-3
    assert flight["tilt"][:, HOVER].max() < 1e-9
    assert torch.linalg.vector_norm(flight["vel"][:, HOVER], dim=-1).max() < 1e-9
    assert torch.allclose(flight["thrust"][:, HOVER], _t(p.hover_thrust), rtol=1e-12, atol=0)
    assert (flight["yaw"][:, HOVER] - YAW0).abs().max() < 1e-9


def test_perturbed_start_settles(flight):
    """20 deg of tilt and 2 rad/s about every body axis: level and (nearly) at rest after
    3 s, back on the heading setpoint."""
    later = flight["t"] >= 3.0
    assert flight["tilt"][:, PERTURBED].max() > math.radians(19.0)  # it did start tilted
    assert flight["tilt"][later, PERTURBED].max() < math.radians(1.0)
    assert torch.linalg.vector_norm(flight["vel"][later, PERTURBED], dim=-1).max() < 0.05
    assert torch.linalg.vector_norm(flight["omega"][later, PERTURBED], dim=-1).max() < 0.05
    assert flight["tilt"][-1, PERTURBED] < math.radians(0.01)
    assert torch.linalg.vector_norm(flight["vel"][-1, PERTURBED]) < 1e-3
    assert abs(float(flight["yaw"][-1, PERTURBED]) - YAW0) < 1e-3


# --- step responses against docs/dynamics.md -------------------------------------------------

def _crossing(t: list[float], y: list[float], level: float) -> float:
    t_prev, y_prev = 0.0, 0.0
    for ti, yi in zip(t, y, strict=True):
        if yi >= level:
            return t_prev + (level - y_prev) / (yi - y_prev) * (ti - t_prev)
        t_prev, y_prev = ti, yi
    raise AssertionError(f"the response never reaches {level}")


def _rise_and_overshoot(t: torch.Tensor, y: torch.Tensor) -> tuple[float, float]:
    """10-90 % rise time (s, crossings interpolated) and overshoot (%) of a unit step."""
    tl, yl = t.tolist(), y.tolist()
    return (_crossing(tl, yl, 0.9) - _crossing(tl, yl, 0.1),
            max(0.0, 100.0 * (max(yl) - 1.0)))


def _documented_steps() -> dict[tuple[str, str], tuple[float, float]]:
    """(preset, step) -> (rise s, overshoot %) from the table after TABLE_MARKER."""
    lines = DOCS.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(TABLE_MARKER))
    rows = {}
    for line in lines[start + 1:]:
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] in quad.PRESETS:
            rows[cells[0], cells[1]] = (float(cells[2]), float(cells[4]))
    return rows


def test_docs_table_lists_every_preset_and_step():
    assert set(_documented_steps()) == {(p, s) for p in quad.PRESETS
                                        for s in ("vx", "vz", "yaw rate")}


def test_step_responses_match_the_documented_table(flight):
    """1 m/s in x, 1 m/s in z, 1 rad/s of yaw rate from hover: rise time within 20 % of
    docs/dynamics.md, overshoot within 20 % (or 1 percentage point), and on target at the
    end. The first 5 s, as the script."""
    p, t5 = flight["params"], flight["t"][:250]
    doc = _documented_steps()
    signals = {"vx": flight["vel"][:250, STEP_X, 0], "vz": flight["vel"][:250, STEP_Z, 2],
               "yaw rate": flight["yaw_rate"][:250, STEP_YAW]}
    for step, y in signals.items():
        rise, overshoot = _rise_and_overshoot(t5, y)
        doc_rise, doc_over = doc[p.name, step]
        assert abs(rise - doc_rise) <= 0.2 * doc_rise, (step, rise, doc_rise)
        assert abs(overshoot - doc_over) <= max(0.2 * doc_over, 1.0), (step, overshoot, doc_over)
    assert abs(float(flight["vel"][-1, STEP_X, 0]) - 1.0) < 1e-3
    assert abs(float(flight["vel"][-1, STEP_Z, 2]) - 1.0) < 1e-3
    assert abs(float(flight["yaw_rate"][-1, STEP_YAW]) - 1.0) < 1e-3


def test_steps_stay_on_their_axis(flight):
    """The x step holds altitude and y, the z step and the yaw step stay level, the yaw
    step does not move."""
    vel = flight["vel"]
    assert vel[:, STEP_X, 1].abs().max() < 2e-3  # (yawed 0.3 rad: a little coupling)
    assert vel[:, STEP_X, 2].abs().max() < 0.02  # thrust follows the tilt via f . z_body
    assert torch.linalg.vector_norm(vel[:, STEP_Z, :2], dim=-1).max() < 1e-9
    assert flight["tilt"][:, STEP_Z].max() < 1e-9
    assert torch.linalg.vector_norm(vel[:, STEP_YAW], dim=-1).max() < 1e-9
    assert flight["tilt"][:, STEP_YAW].max() < 1e-9


# --- limits --------------------------------------------------------------------------------

def test_limits_hold_under_huge_commands(flight):
    """A 100 m/s sideways velocity command and desired accelerations of hundreds of m/s^2
    (WILD, with a 5 rad/s yaw-rate command, beyond rate_max[2]; HEADING, from 3 rad off
    its heading setpoint): the tilt stays within tilt_max (it does reach it), the thrust
    within its bounds, the body rates near rate_max, the quaternion unit."""
    p = flight["params"]
    tilt_max = flight["tilt"][:, [SIDEWAYS, WILD, HEADING]].max()
    assert tilt_max <= p.tilt_max + math.radians(0.5)
    assert tilt_max >= p.tilt_max - math.radians(1.0)  # the limit was really hit
    thrust = flight["thrust"]
    assert thrust.min() >= p.thrust_min - 1e-12 and thrust.max() <= p.thrust_max + 1e-12
    assert thrust[:, WILD].max() >= 0.999 * p.thrust_max  # both thrust bounds were hit
    assert thrust[:, WILD].min() <= 0.1 * p.hover_thrust
    rates = flight["omega"].abs().amax(dim=(0, 1))
    assert torch.all(rates <= 1.25 * _t(p.rate_max)), rates
    # the heading setpoint does not run away from the heading (5 rad/s command)
    lead = torch.remainder(flight["yaw_ref"] - flight["yaw"] + math.pi, 2 * math.pi) - math.pi
    assert lead.abs().max() <= p.yaw_lead_max + 1e-9
    assert (flight["qnorm"] - 1.0).abs().max() < 1e-12
    for name in ("pos", "vel", "omega"):
        assert torch.isfinite(flight[name]).all()


# --- energy ----------------------------------------------------------------------------------

def _coast(params: quad.QuadrotorParams, state: quad.QuadState, steps: int
           ) -> list[quad.QuadState]:
    """``steps`` steps with zero desired acceleration and yaw rate; every state, the first
    included."""
    out = [state]
    zeros_a = torch.zeros_like(state.vel)
    zeros_r = torch.zeros_like(state.thrust)
    with torch.inference_mode():
        for _ in range(steps):
            out.append(quad.step(params, out[-1], zeros_a, zeros_r, DT))
    return out


def _thrust_off(params: quad.QuadrotorParams, **kw) -> quad.QuadrotorParams:
    return replace(params, thrust_min=0.0, thrust_max=0.0, **kw)


def _unpowered_state(params, pos, vel, quat, omega) -> quad.QuadState:
    state = quad.hover_state(params, _t(pos))
    return state._replace(vel=_t(vel), quat=quat, omega=_t(omega),
                          thrust=torch.zeros_like(state.thrust))


@pytest.fixture(scope="module")
def coasting() -> tuple[quad.QuadrotorParams, list[quad.QuadState]]:
    """Crazyflie, thrust and torques off, no drag, 2 s: drone 0 thrown (level, not
    spinning), drone 1 spinning about a non-principal axis while it falls."""
    p = _thrust_off(quad.preset("crazyflie"), drag=(0.0, 0.0, 0.0), torque_max=(0.0,) * 3)
    quat = quad.quat_from_euler(_t([0.0, 0.4]), _t([0.0, -0.7]), _t([0.0, 1.0]))
    state = _unpowered_state(p, [[0.0, 0.0, 10.0], [0.0, 0.0, 10.0]],
                             [[1.0, -0.5, 3.0], [1.0, -0.5, 3.0]], quat,
                             [[0.0, 0.0, 0.0], [3.0, -2.0, 5.0]])
    return p, _coast(p, state, 100)


def test_free_fall_conserves_energy_and_follows_the_parabola(coasting):
    p, states = coasting
    e0 = quad.energy(p, states[0])[0]
    for s in states[1:]:
        e = quad.energy(p, s)[0]
        assert ((e - e0) / e0).abs().max() < 1e-9  # trapezoidal position: exact
    t = DT * (len(states) - 1)
    v0 = _t([1.0, -0.5, 3.0])
    exact = _t([0.0, 0.0, 10.0]) + v0 * t - _t([0.0, 0.0, 0.5 * p.gravity * t * t])
    assert torch.allclose(states[-1].pos, exact.expand(2, 3), rtol=0, atol=1e-9)
    assert torch.allclose(states[-1].vel, (v0 - _t([0.0, 0.0, p.gravity * t])).expand(2, 3),
                          rtol=0, atol=1e-9)
    assert torch.equal(states[-1].omega[0], torch.zeros(3, dtype=F64))  # nothing spins it


def _spin_invariants(params, states) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per state: rotational energy, |J omega| and the world angular momentum R J omega."""
    inertia = _t(params.inertia)
    e_rot = torch.stack([quad.energy(params, s)[1] for s in states])
    body_l = torch.stack([inertia * s.omega for s in states])
    world_l = torch.stack([(quad.quat_to_rotmat(s.quat) @ (inertia * s.omega).unsqueeze(-1))
                           .squeeze(-1) for s in states])
    return e_rot, torch.linalg.vector_norm(body_l, dim=-1), world_l


def test_torque_free_spin_conserves_energy_and_momentum(coasting):
    """Axisymmetric Crazyflie (Jx = Jy): 0.5 omega.J omega, |J omega| and omega_z constant,
    the world angular momentum fixed."""
    p, states = coasting
    e_rot, l_norm, world_l = _spin_invariants(p, states)
    assert ((e_rot[:, 1] - e_rot[0, 1]) / e_rot[0, 1]).abs().max() < 1e-6
    assert ((l_norm[:, 1] - l_norm[0, 1]) / l_norm[0, 1]).abs().max() < 1e-6
    assert (torch.linalg.vector_norm(world_l[:, 1] - world_l[0, 1], dim=-1)
            / l_norm[0, 1]).max() < 1e-4
    omega_z = torch.stack([s.omega[1, 2] for s in states])
    assert (omega_z - 5.0).abs().max() < 1e-9
    # it really precesses: the body rate turns (about 40 deg for these numbers)
    w0, w1 = states[0].omega[1, :2], states[-1].omega[1, :2]
    assert torch.linalg.vector_norm(w1 - w0) > 0.5


def test_torque_free_spin_triaxial():
    """Three different moments of inertia, a rate near the unstable middle axis (the
    body rate changes a lot, the invariants must not): 0.6 s."""
    p = _thrust_off(quad.preset("crazyflie"), drag=(0.0, 0.0, 0.0), torque_max=(0.0,) * 3,
                    inertia=(1.0e-5, 2.0e-5, 3.0e-5))
    state = _unpowered_state(p, [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]],
                             quad.quat_from_euler(_t([0.2]), _t([0.1]), _t([0.0])),
                             [[0.3, 6.0, 0.3]])
    states = _coast(p, state, 30)
    e_rot, l_norm, world_l = _spin_invariants(p, states)
    assert ((e_rot - e_rot[0]) / e_rot[0]).abs().max() < 1e-6
    assert ((l_norm - l_norm[0]) / l_norm[0]).abs().max() < 1e-6
    assert (torch.linalg.vector_norm(world_l - world_l[0], dim=-1) / l_norm[0]).max() < 1e-4
    assert (states[-1].omega - states[0].omega).abs().max() > 1.0  # it does tumble


def test_drag_only_removes_energy():
    """Thrust off, the preset's (anisotropic) drag, torques on: 0.5 m v^2 + m g z drops
    at every step, level or tumbling."""
    p = _thrust_off(quad.preset("crazyflie"))
    quat = quad.quat_from_euler(_t([0.0, 0.5]), _t([0.0, -0.3]), _t([0.0, 1.0]))
    state = _unpowered_state(p, [[0.0, 0.0, 10.0]] * 2, [[2.0, 1.0, 3.0]] * 2, quat,
                             [[0.0, 0.0, 0.0], [4.0, -3.0, 2.0]])
    energies = torch.stack([quad.energy(p, s)[0] for s in _coast(p, state, 30)])
    assert (energies[1:] - energies[:-1]).max() < 0.0
    assert torch.all(energies[0] - energies[-1] > 0.01)


def test_isotropic_drag_matches_the_exponential():
    """Thrust off, isotropic drag d (any attitude feels R d I R^T = d I): v' = -g e_z -
    (d/m) v has the closed form v_inf + (v0 - v_inf) exp(-k t), k = d / m, v_inf = -g/k e_z;
    level and tumbling drones alike, to the integrator's first-order error."""
    p0 = quad.preset("crazyflie")
    d = p0.drag[0]
    p = _thrust_off(p0, drag=(d, d, d))
    quat = quad.quat_from_euler(_t([0.0, 0.5]), _t([0.0, -0.3]), _t([0.0, 1.0]))
    v0 = _t([2.0, 1.0, 3.0])
    state = _unpowered_state(p, [[0.0, 0.0, 10.0]] * 2, [[2.0, 1.0, 3.0]] * 2, quat,
                             [[0.0, 0.0, 0.0], [4.0, -3.0, 2.0]])
    end = _coast(p, state, 30)[-1]
    k, t = d / p.mass, 30 * DT
    v_inf = _t([0.0, 0.0, -p.gravity / k])
    v_exact = v_inf + (v0 - v_inf) * math.exp(-k * t)
    p_exact = _t([0.0, 0.0, 10.0]) + v_inf * t + (v0 - v_inf) * (1.0 - math.exp(-k * t)) / k
    # explicit Euler in v: error ~ (h / 2) |v'(t) - v'(0)| = 1.7e-3 m/s here
    assert torch.linalg.vector_norm(end.vel - v_exact, dim=-1).max() < 3e-3
    assert torch.linalg.vector_norm(end.pos - p_exact, dim=-1).max() < 3e-3
    # without drag it would be 0.32 m/s off: the tolerance sees a drag error of 1 %
    assert torch.linalg.vector_norm(v0 - _t([0.0, 0.0, p.gravity * t]) - v_exact) > 0.3


# --- batching and dtypes ---------------------------------------------------------------------

def _random_batch(params, shape, dtype, seed=0):
    gen = torch.Generator().manual_seed(seed)

    def rand(*s):
        return torch.rand(*shape, *s, generator=gen, dtype=F64)

    quat = torch.randn(*shape, 4, generator=gen, dtype=F64)
    quat = quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True)
    state = quad.QuadState(
        pos=4.0 * rand(3) - 2.0, vel=2.0 * rand(3) - 1.0, quat=quat,
        omega=4.0 * rand(3) - 2.0, thrust=params.thrust_max * (0.3 + 0.6 * rand()),
        torque=_t(params.torque_max) * (rand(3) - 0.5), yaw_ref=2.0 * math.pi * rand() - math.pi)
    v_cmd = 6.0 * rand(3) - 3.0
    yaw_rate = 3.0 * rand() - 1.5
    cast = [t.to(dtype) for t in (*state, v_cmd, yaw_rate)]
    return quad.QuadState(*cast[:7]), cast[7], cast[8]


def _assert_close(got: torch.Tensor, want: torch.Tensor, atol: float, rtol: float = 0.0,
                  msg: str = "") -> None:
    """|got - want| <= atol + rtol |want| elementwise, same shape (torch.testing's
    assert_close imports much of torch on first use: seconds of this file's budget)."""
    assert got.shape == want.shape, (msg, got.shape, want.shape)
    err = (got - want).abs() - rtol * want.abs()
    assert float(err.max()) <= atol, (msg, float((got - want).abs().max()))


def _fly(params, state, v_cmd, yaw_rate, steps=10):
    with torch.inference_mode():
        for _ in range(steps):
            state = quad.step_velocity(params, state, v_cmd, yaw_rate, DT)
    return state


def test_batch_equals_single_drones():
    """A [B, N] = [2, 3] batch of random drones and commands steps exactly as each drone
    on its own (5 steps)."""
    p = quad.preset("crazyflie")
    state, v_cmd, yaw_rate = _random_batch(p, (2, 3), F64)
    batched = _fly(p, state, v_cmd, yaw_rate, steps=5)
    assert batched.pos.shape == (2, 3, 3) and batched.thrust.shape == (2, 3)
    for b in range(2):
        for n in range(3):
            alone = _fly(p, quad.QuadState(*(f[b, n] for f in state)), v_cmd[b, n],
                         yaw_rate[b, n], steps=5)
            for name, got, want in zip(quad.QuadState._fields, batched, alone, strict=True):
                _assert_close(got[b, n], want, atol=1e-12, msg=name)


def test_float32_follows_float64():
    """Each dtype stays itself, and float32 tracks float64 to float32 accuracy."""
    p = quad.preset("tello")
    s64, v64, r64 = _random_batch(p, (4,), F64, seed=1)
    s32, v32, r32 = _random_batch(p, (4,), torch.float32, seed=1)
    out64, out32 = _fly(p, s64, v64, r64), _fly(p, s32, v32, r32)
    for name, a, b in zip(quad.QuadState._fields, out64, out32, strict=True):
        assert a.dtype == F64 and b.dtype == torch.float32, name
        _assert_close(b.double(), a, atol=1e-4, rtol=1e-4, msg=name)


# --- parameters ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", quad.PRESETS)
def test_feasible_accel_is_reachable_in_every_direction(name):
    """With no drag, a desired acceleration of norm feasible_accel in any direction is
    what the drone does once its attitude has settled (0.8 s); 5 % more in the worst
    direction (tilt_max below the horizontal, the tilt cone's nearest point) is not."""
    p = replace(quad.preset(name), drag=(0.0, 0.0, 0.0))
    reach = quad.feasible_accel(p)
    a, c = p.tilt_max, math.sqrt(0.5)
    dirs = _t([[1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [c, 0, c], [-c, 0, -c],
               [0.5 * c, 0.5 * c, -0.5 * math.sqrt(3.0)],
               [math.cos(a), 0.0, -math.sin(a)], [0.0, math.cos(a), -math.sin(a)]])
    acc = 0.995 * reach * dirs
    acc[-1] = 1.05 * reach * dirs[-1]
    state = quad.hover_state(p, torch.zeros(len(dirs), 3, dtype=F64))
    zeros = torch.zeros(len(dirs), dtype=F64)
    with torch.inference_mode():
        for _ in range(40):
            prev, state = state, quad.step(p, state, acc, zeros, DT)
    got = (state.vel - prev.vel) / DT
    err = torch.linalg.vector_norm(got - acc, dim=-1)
    assert err[:-1].max() < 0.01 * reach, err
    assert err[-1] > 0.02 * reach, err


def test_for_point_mass_limits():
    p = quad.preset("tello")
    reach = quad.feasible_accel(p)
    q = quad.for_point_mass(p, reach)
    assert q.accel_max == reach and q.k_vel == p.k_vel and q.mass == p.mass
    assert quad.for_point_mass(p, 1.0, tau=0.25).k_vel == pytest.approx(4.0)
    for bad in (1.01 * reach, 0.0, -1.0, 8.0):  # 8 m/s^2, the point mass's default
        with pytest.raises(ValueError, match="not reachable"):
            quad.for_point_mass(p, bad)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown 'x'"):
        quad.preset("x")


# --- torch.compile ---------------------------------------------------------------------------

@pytest.mark.skipif(os.environ.get("RESFORM_SKIP_COMPILE") == "1",
                    reason="RESFORM_SKIP_COMPILE=1")
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_compiled_step_velocity_matches_eager():
    """inductor, one graph (fullgraph), five steps from random states to 1e-5. One
    sub-step per step: the sub-step loop is unrolled, so the graph and its compile time
    (about 25 s cold on 2 cores, 160 s with the preset's 8 sub-steps) grow with it; each
    sub-step is the same code. Skipped where torch.compile or a C++ compiler is missing."""
    if not hasattr(torch, "compile") or not torch._dynamo.is_dynamo_supported():
        pytest.skip("torch.compile is not supported here")
    if not any(shutil.which(c) for c in (os.environ.get("CXX") or "g++", "c++", "clang++")):
        pytest.skip("no C++ compiler for inductor")
    torch._dynamo.reset()
    p = replace(quad.preset("crazyflie"), substeps=1)
    state, v_cmd, yaw_rate = _random_batch(p, (4,), torch.float32, seed=2)
    compiled = torch.compile(quad.step_velocity, fullgraph=True, dynamic=False)
    eager_state, comp_state = state, state
    with torch.inference_mode():
        for _ in range(5):
            eager_state = quad.step_velocity(p, eager_state, v_cmd, yaw_rate, DT)
            comp_state = compiled(p, comp_state, v_cmd, yaw_rate, DT)
    for name, a, b in zip(quad.QuadState._fields, comp_state, eager_state, strict=True):
        _assert_close(a, b, atol=1e-5, msg=name)
