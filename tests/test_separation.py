"""The separation push (resform.control.separation): known answers, the wrapper on a law,
and ``sep-<name>``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from resform.control import separation
from resform.evaluation.controllers import UnknownControllerError, make_controller
from resform.evaluation.rollout import Simulator, run_episodes
from resform.simulation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _sep():
    return separation


def test_the_push_is_away_from_close_neighbours_only_and_bounded():
    sep = _sep()
    # one neighbour 0.15 m east (half of d_safe = 0.3): 1 m/s west; one at 0.5 m: nothing;
    # a masked one at 0.01 m: nothing
    rel = torch.tensor([[[[0.15, 0.0, 0.0], [0.5, 0.0, 0.0], [0.01, 0.0, 0.0]]]])
    mask = torch.tensor([[[True, True, False]]])
    push = sep.separation_velocity(rel, mask, 0.3)
    assert torch.allclose(push, torch.tensor([[[-1.0, 0.0, 0.0]]]), atol=1e-6)
    # two opposite neighbours cancel; the third, 0.01 m north, pushes (0.29 / 0.3) * 2 m/s
    # south
    rel = torch.tensor([[[[0.01, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]]])
    push = sep.separation_velocity(rel, torch.ones(1, 1, 3, dtype=torch.bool), 0.3)
    assert torch.allclose(push, torch.tensor([[[0.0, -0.29 / 0.3 * 2.0, 0.0]]]), atol=1e-5)
    # three on the same side: 5.8 m/s summed, clipped to the gain, 2 m/s, still west
    rel = torch.tensor([[[[0.01, 0.0, 0.0], [0.01, 0.001, 0.0], [0.01, -0.001, 0.0]]]])
    push = sep.separation_velocity(rel, torch.ones(1, 1, 3, dtype=torch.bool), 0.3)
    assert abs(float(torch.linalg.vector_norm(push)) - sep.K_SEP) < 1e-5
    assert float(push[0, 0, 0]) < -1.99


def test_the_wrapper_changes_nothing_when_no_one_is_close():
    sep = _sep()
    scen = load_scenario("circle")  # slots 0.5 m or more apart, beyond d_safe = 0.3 m
    out = Simulator(scen, seed=0).reset(2)
    law = make_controller("relay-reach", scen, None)
    wrapped = sep.Separated(make_controller("relay-reach", scen, None), scen)
    assert torch.equal(law(out.meas, out.obs), wrapped(out.meas, out.obs))


def test_the_wrapper_adds_the_push_to_the_command():
    sep = _sep()
    scen = load_scenario("circle")
    out = Simulator(scen, seed=0).reset(2)
    # every follower senses one drone 0.15 m east of it and nothing else: 1 m/s west
    rel = torch.zeros_like(out.meas.nbr_rel)
    rel[..., 0, 0] = 0.15
    mask = torch.zeros_like(out.meas.nbr_mask)
    mask[..., 0] = True
    meas = out.meas._replace(nbr_rel=rel, nbr_mask=mask)
    plain = make_controller("relay-reach", scen, None)(meas, out.obs)
    wrapped = sep.Separated(make_controller("relay-reach", scen, None), scen)(meas, out.obs)
    want = plain.clone()
    want[..., 0] = (want[..., 0] - 1.0 / scen.dynamics.v_max).clamp(-1.0, 1.0)
    assert torch.allclose(wrapped, want, atol=1e-6)
    assert not torch.allclose(wrapped, plain)


def test_ahead_pushes_away_from_where_the_neighbour_will_be():
    sep = _sep()
    scen = load_scenario("valx-01")  # a declared measurement delay
    assert scen.sensing.delay > 0
    out = Simulator(scen, seed=0).reset(2)
    # one drone 0.5 m east (beyond d_safe), closing at 1 m/s: in 0.35 s it is 0.15 m away
    rel = torch.zeros_like(out.meas.nbr_rel)
    rel[..., 0, 0] = 0.5
    vel = out.meas.ego_vel[..., None, :].expand_as(out.meas.nbr_vel).clone()
    vel[..., 0, 0] -= 1.0
    mask = torch.zeros_like(out.meas.nbr_mask)
    mask[..., 0] = True
    meas = out.meas._replace(nbr_rel=rel, nbr_vel=vel, nbr_mask=mask)
    plain = make_controller("relay-reach", scen, None)(meas, out.obs)
    now = sep.Separated(make_controller("relay-reach", scen, None), scen, ahead=False,
                        horizon=0.0)
    assert now.lead == 0.0 and torch.allclose(now(meas, out.obs), plain)
    ahead = sep.Separated(make_controller("relay-reach", scen, None), scen, horizon=0.0)
    assert abs(ahead.lead - scen.sensing.delay * scen.dt) < 1e-12
    ahead.lead = 0.35
    want = plain.clone()
    want[..., 0] = (want[..., 0] - 1.0 / scen.dynamics.v_max).clamp(-1.0, 1.0)
    assert torch.allclose(ahead(meas, out.obs), want, atol=1e-5)


def test_the_horizon_pushes_from_the_closest_approach():
    """A neighbour 1 m east and 0.1 m north, closing at 2 m/s along x: its closest approach
    is 0.5 s away (0.1 m north); within a 0.3 s horizon it is at 0.4 m east; a neighbour at
    rest relative to the follower, or one moving away, is where it is for any horizon.
    NumPy and torch agree (the flight runs the NumPy one)."""
    from types import SimpleNamespace

    import numpy as np

    sep = _sep()
    rel = torch.tensor([[[[1.0, 0.1, 0.0], [0.2, 0.0, 0.0], [0.2, 0.0, 0.0]]]])
    vel = torch.tensor([[[[-2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]])
    meas = SimpleNamespace(nbr_rel=rel, nbr_vel=vel, ego_vel=torch.zeros(1, 1, 3))
    got = sep.predicted_neighbours(meas, 0.0, 0.3)
    assert torch.allclose(got[0, 0], torch.tensor([[0.4, 0.1, 0.0], [0.2, 0.0, 0.0],
                                                   [0.2, 0.0, 0.0]]), atol=1e-6)
    assert torch.allclose(sep.predicted_neighbours(meas, 0.0, 1.0)[0, 0, 0],
                          torch.tensor([0.0, 0.1, 0.0]), atol=1e-6)
    assert torch.equal(sep.predicted_neighbours(meas, 0.0), rel)  # no horizon: as it is
    as_np = SimpleNamespace(**{k: v.numpy() for k, v in vars(meas).items()})
    np.testing.assert_allclose(sep.predicted_neighbours(as_np, 0.05, 0.3),
                               sep.predicted_neighbours(meas, 0.05, 0.3).numpy(), atol=1e-6)


def test_a_predicted_contact_pushes_along_where_the_neighbour_is():
    """Head-on: a neighbour 0.2 m east closing at 1 m/s along x reaches the follower within
    the horizon; its closest approach (0, 0, 0) has no direction, so the push is along the
    neighbour's present bearing, west, at the full 2 m/s; never zero."""
    from types import SimpleNamespace

    sep = _sep()
    meas = SimpleNamespace(nbr_rel=torch.tensor([[[[0.2, 0.0, 0.0]]]]),
                           nbr_vel=torch.tensor([[[[-1.0, 0.0, 0.0]]]]),
                           ego_vel=torch.zeros(1, 1, 3),
                           nbr_mask=torch.ones(1, 1, 1, dtype=torch.bool))
    assert torch.allclose(sep.predicted_neighbours(meas, 0.0, 0.3), torch.zeros(1, 1, 1, 3))
    cmd = sep.separated_command(torch.zeros(1, 1, 3), meas, 0.3, 0.0, 3.0, sep.HORIZON)
    assert torch.allclose(cmd, torch.tensor([[[-2.0, 0.0, 0.0]]]), atol=1e-4)
    before = sep.separated_command(torch.zeros(1, 1, 3), meas, 0.3, 0.0, 3.0, 0.0)
    assert torch.allclose(before, torch.tensor([[[-2.0 / 3.0, 0.0, 0.0]]]), atol=1e-6)
    # 0.5 mm off the head-on course the approach has its own direction (north): pushed
    # south at nearly the full 2 m/s, not along the bearing (the 1 um floor, not 1 mm)
    off = SimpleNamespace(**{**vars(meas), "nbr_rel": torch.tensor([[[[0.2, 5e-4, 0.0]]]])})
    cmd = sep.separated_command(torch.zeros(1, 1, 3), off, 0.3, 0.0, 3.0, sep.HORIZON)
    assert cmd[0, 0, 1] < -1.99 and abs(float(cmd[0, 0, 0])) < 1e-3


def test_sep_name_wraps_any_controller_and_flies():
    scen = load_scenario("valx-05")  # every follower jammed, a sensing delay, collisions
    ctrl = make_controller("sep-relay-reach", scen)
    assert isinstance(ctrl, separation.Separated) and ctrl.lead > 0
    assert ctrl.horizon == separation.HORIZON == 0.3  # sep-<name> looks 0.3 s ahead
    assert isinstance(make_controller("sep-guard-displacement", scen).inner.inner,
                      type(make_controller("displacement", scen)))
    with pytest.raises(UnknownControllerError, match="sep-<any of them>"):
        make_controller("sep-no-such-law", scen)
    # the measurement's case: fewer collisions than the law alone (10 episodes at seed 500
    # gave cr 0.047 -> 0.000, docs/separation_ahead_validation.txt)
    plain = run_episodes(scen, make_controller("relay-reach", scen), "p", episodes=10,
                         seed=500).summary()["collision_rate"]
    sep = run_episodes(scen, ctrl, "s", episodes=10, seed=500).summary()["collision_rate"]
    assert sep < plain


def test_the_script_reproduces_through_the_package():
    spec = importlib.util.spec_from_file_location("separation_script",
                                                  ROOT / "scripts" / "separation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.Separated is separation.Separated


def _flight(source: str, **control):  # noqa: ANN202
    """The paper's flight config with ``policy.source = source``, f3's slot moved to 0.2 m
    east of f2's (slots may be 0.15 m apart) and ``control`` overrides."""
    import dataclasses

    from resform.deployment.flight_config import load_flight_config

    cfg = load_flight_config("paper_flight")
    offsets = list(cfg.offsets)
    offsets[1] = (offsets[0][0] + 0.2, offsets[0][1], 0.0)
    return cfg.with_(offsets=tuple(offsets),
                     policy=dataclasses.replace(cfg.policy, source=source),
                     control=dataclasses.replace(cfg.control, **control))


def _tick(cfg, vel=None):  # noqa: ANN001, ANN202
    """One unjammed tick of ``cfg``'s policy with every drone on its slot, hovering at 1 m
    (``vel``: the drones' velocities, default at rest): the world commands ``[N, 3]``."""
    import numpy as np

    from resform.deployment.formation import FormationController
    from resform.deployment.policy import load_flight_policy

    ctl = FormationController(cfg, load_flight_policy(cfg))
    ctl.att_targets[:] = False
    pos = np.array([0.0, -1.5, 1.0]) + np.asarray(cfg.offsets_all)
    vel = np.zeros_like(pos) if vel is None else vel
    return ctl.step(pos, vel, np.ones(cfg.n_drones, bool), pos[0], vel[0], np.zeros(3)).cmd


def test_flight_flies_sep_with_the_push_on_the_law():
    """``policy.source = "sep-relay-reach"`` flies ``relay-reach`` plus the simulator's
    push: two followers on slots 0.2 m apart, at rest, are pushed apart at
    ``2 (0.3 - 0.2) / 0.3 = 2/3`` m/s, the others not at all; clipped to
    ``limits.v_max``; the push acts ``control.law_latency`` ahead, on the closest approach
    within the 0.3 s horizon."""
    import dataclasses

    import numpy as np

    from resform.deployment.policy import LawPolicy, load_flight_policy

    assert isinstance(load_flight_policy(_flight("sep-relay-reach")), LawPolicy)
    assert load_flight_policy(_flight("sep-relay-reach")).name == "relay-reach"
    plain, sep = _tick(_flight("relay-reach")), _tick(_flight("sep-relay-reach"))
    np.testing.assert_allclose(plain[1:], 0.0, atol=1e-6)  # on its slots: nothing to do
    push = np.zeros_like(sep)
    push[1, 0], push[2, 0] = -2.0 / 3.0, 2.0 / 3.0  # f2 west, f3 east
    np.testing.assert_allclose(sep - plain, push, atol=1e-5)
    slow = _flight("sep-relay-reach")
    slow = slow.with_(limits=dataclasses.replace(slow.limits, v_max=(0.5, 0.5, 0.5)))
    np.testing.assert_allclose(_tick(slow)[2], [0.5, 0.0, 0.0], atol=1e-6)
    # f3 flying west at 0.5 m/s towards f2: its closest approach within 0.3 s is 0.05 m
    # (push 2 (0.3 - 0.05) / 0.3 = 5/3 m/s); with 0.1 s of latency it starts 0.15 m away
    # and reaches contact (a head-on course: the push is along where f2 is, 2 m/s). Limits
    # raised so that the law's own reply to the motion is not clipped with it.
    vel = np.zeros((5, 3))
    vel[2, 0] = -0.5

    def fast(source: str, latency: float):  # noqa: ANN202
        cfg = _flight(source, law_latency=latency)
        return cfg.with_(limits=dataclasses.replace(cfg.limits, v_max=(3.0, 3.0, 3.0)))

    for latency, want in ((0.0, 5.0 / 3.0), (0.1, 2.0)):
        diff = _tick(fast("sep-relay-reach", latency), vel) - _tick(fast("relay-reach", latency),
                                                                     vel)
        np.testing.assert_allclose(diff[2], [want, 0.0, 0.0], atol=1e-5)


def test_flight_sep_names_are_checked(tmp_path, monkeypatch):
    from resform.deployment.errors import FlightError
    from resform.deployment.policy import load_flight_policy, separation_source

    assert separation_source("sep-gat-dr") == ("gat-dr", True)
    assert separation_source("relay-reach") == ("relay-reach", False)
    # a policy file named sep-...: the file itself; with the prefix, the file with the push
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sep-model.onnx").write_bytes(b"")
    assert separation_source("sep-model.onnx") == ("sep-model.onnx", False)
    assert separation_source("sep-sep-model.onnx") == ("sep-model.onnx", True)
    for bad in ("sep-", "sep-sep-relay-reach"):
        with pytest.raises(FlightError, match="takes one policy name"):
            load_flight_policy(_flight(bad))
