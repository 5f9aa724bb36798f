"""Trajectory pool: analytic velocity/acceleration against finite differences."""

from __future__ import annotations

import pytest
import torch

from resform.simulation.scenario import Trajectory
from resform.simulation.trajectories import TRAJECTORY_PARAMS, evaluate, reference_table

TYPES = [t for t in TRAJECTORY_PARAMS if t != "hover"]


@pytest.mark.parametrize("ttype", TYPES)
def test_velocity_and_acceleration_match_finite_differences(ttype):
    traj = Trajectory(ttype, dict(TRAJECTORY_PARAMS[ttype]))
    t = torch.linspace(0.013, 19.7, 600, dtype=torch.float64)
    h = 1e-5
    p, v, a = evaluate(traj, t)
    pp, vp, _ = evaluate(traj, t + h)
    pm, vm, _ = evaluate(traj, t - h)
    fd_v = (pp - pm) / (2 * h)
    fd_a = (vp - vm) / (2 * h)
    assert torch.allclose(v, fd_v, atol=1e-6), (v - fd_v).abs().max()
    assert torch.allclose(a, fd_a, atol=1e-5), (a - fd_a).abs().max()
    assert v.abs().max() > 0.1  # it moves


def test_paper_circle_formula():
    traj = Trajectory("circle", {"radius": 2.0, "omega": 1.0})
    t = torch.tensor([0.0, 1.0], dtype=torch.float64)
    p, v, _ = evaluate(traj, t)
    assert torch.allclose(p[1], torch.tensor([2 * torch.cos(torch.tensor(1.0)),
                                              2 * torch.sin(torch.tensor(1.0)), 0.0],
                                             dtype=torch.float64))
    assert torch.allclose(v.norm(dim=-1), torch.full((2,), 2.0, dtype=torch.float64))


def test_square_side_and_line_length():
    sq = Trajectory("square", {"side": 3.0, "side_time": 3.0})
    t = torch.tensor([0.0, 3.0, 6.0, 9.0, 12.0], dtype=torch.float64)
    p, v, _ = evaluate(sq, t)
    corners = torch.tensor([[0, 0, 0], [3, 0, 0], [3, 3, 0], [0, 3, 0], [0, 0, 0]],
                           dtype=torch.float64)
    assert torch.allclose(p, corners, atol=1e-9)
    assert torch.allclose(v, torch.zeros_like(v), atol=1e-9)  # smooth stop at corners
    line = Trajectory("line_y", {"length": 4.0, "period": 8.0})
    p, _, _ = evaluate(line, torch.tensor([0.0, 4.0], dtype=torch.float64))
    assert torch.allclose(p[1] - p[0], torch.tensor([0.0, 4.0, 0.0], dtype=torch.float64))


def test_reference_table_starts_at_zero():
    trajs = tuple(Trajectory(t, dict(TRAJECTORY_PARAMS[t])) for t in TRAJECTORY_PARAMS)
    table = reference_table(trajs, 0.02, 100)
    assert table.shape == (len(trajs), 101, 9)
    assert torch.all(table[:, 0, :3] == 0)


def test_numpy_evaluation_matches_the_torch_derivatives():
    """The flight runtime's NumPy path (central differences of the same closed form) agrees
    with the simulator's forward-mode derivatives on every trajectory type."""
    import numpy as np

    from resform.simulation.trajectories import evaluate_numpy

    t = torch.linspace(0.0, 20.0, 2001, dtype=torch.float64)
    for kind, params in TRAJECTORY_PARAMS.items():
        traj = Trajectory(type=kind, params=dict(params))
        want = evaluate(traj, t)
        got = evaluate_numpy(traj, t.numpy())
        assert all(isinstance(g, np.ndarray) for g in got)
        np.testing.assert_allclose(got[0], want[0].numpy(), atol=1e-12, err_msg=kind)
        np.testing.assert_allclose(got[1], want[1].numpy(), atol=1e-5, err_msg=kind)
        np.testing.assert_allclose(got[2], want[2].numpy(), atol=1e-3, err_msg=kind)


def test_tilt_rotates_the_shape_and_its_derivatives():
    """``tilt = 90`` about the x axis puts the circle in the vertical x-z plane (y -> z,
    right-hand rule); velocity and acceleration rotate with it; NumPy agrees."""
    import numpy as np

    from resform.simulation.trajectories import evaluate_numpy, tilt_matrix

    t = torch.linspace(0.0, 6.0, 61, dtype=torch.float64)
    flat = Trajectory("circle", {"radius": 2.0, "omega": 1.0})
    up = Trajectory("circle", {"radius": 2.0, "omega": 1.0, "tilt": 90.0})
    (p0, v0, a0), (p1, v1, a1) = evaluate(flat, t), evaluate(up, t)
    torch.testing.assert_close(p1[:, 0], p0[:, 0])
    torch.testing.assert_close(p1[:, 2], p0[:, 1])
    torch.testing.assert_close(p1[:, 1], torch.zeros_like(t), atol=1e-12, rtol=0)
    for flat_d, up_d in ((v0, v1), (a0, a1)):
        torch.testing.assert_close(up_d[:, 2], flat_d[:, 1])
    # any axis: an orthonormal rotation, and the paths keep their shape
    r = torch.tensor(tilt_matrix(37.0, 120.0), dtype=torch.float64)
    torch.testing.assert_close(r @ r.T, torch.eye(3, dtype=torch.float64))
    assert abs(float(torch.linalg.det(r)) - 1.0) < 1e-12
    some = Trajectory("figure_eight", {"scale": 1.2, "omega": 1.0, "tilt": 37.0,
                                       "tilt_axis": 120.0})
    base = evaluate(Trajectory("figure_eight", {"scale": 1.2, "omega": 1.0}), t)[0]
    torch.testing.assert_close(evaluate(some, t)[0], base @ r.T)
    p_np = evaluate_numpy(some, t.numpy())[0]
    np.testing.assert_allclose(p_np, (base @ r.T).numpy(), atol=1e-12)


def test_tilt_in_a_scenario_file(tmp_path):
    from resform.simulation.scenario import ScenarioError, load_scenario

    def write(extra: str):
        f = tmp_path / "s.toml"
        f.write_text('name = "t"\n[formation]\noffsets = [[0.0, 1.0, 0.0]]\n[leader]\n'
                     f'trajectory = {{ type = "circle"{extra} }}\n')
        return f

    sc = load_scenario(write(", tilt = 45.0, tilt_axis = 90"))
    assert sc.trajectories[0].params["tilt"] == 45.0
    assert "tilt" not in load_scenario(write("")).trajectories[0].params
    with pytest.raises(ScenarioError, match="tilt"):
        load_scenario(write(", tilt = 400.0"))
