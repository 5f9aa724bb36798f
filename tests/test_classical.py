"""Classical baselines: the displacement law holds the formation, and the attack hurts it."""

from __future__ import annotations

import torch
from conftest import make_scenario

from resform.control.classical import CLASSICAL, DisplacementController, reference_set
from resform.evaluation.rollout import run_episodes
from resform.simulation.core import Simulator
from resform.simulation.scenario import load_scenario


def test_displacement_holds_formation_without_attack():
    scen = load_scenario("circle-no-attack")
    s = run_episodes(scen, DisplacementController(scen), "displacement", 10, 0).summary()
    assert s["formation_error"] < 0.5  # the paper reports 0.29
    assert s["collision_rate"] <= 0.001


def test_displacement_clearly_worse_under_attack():
    clean = load_scenario("circle-no-attack")
    attacked = load_scenario("circle")
    a = run_episodes(clean, DisplacementController(clean), "d", 10, 0).summary()
    b = run_episodes(attacked, DisplacementController(attacked), "d", 10, 0).summary()
    assert b["attacked_fraction"] > 0.02
    assert b["formation_error"] > 3 * a["formation_error"]
    # the jammed follower (F2, index 0) is the one that suffers
    pf = b["per_follower"]["formation_error"]
    assert pf[0] > 3 * max(pf[1:])


def test_controllers_see_only_blanked_link_under_attack():
    scen = make_scenario(attackers=[{"position": [0.0, 0.0, 1.0], "range": 10.0,
                                     "targets": "all"}])
    out = Simulator(scen).reset(2)
    rel, des, mask = reference_set(out.meas)
    assert not mask[..., 0].any()  # leader slot unusable when jammed
    for name, cls in CLASSICAL.items():
        act = cls(scen)(out.meas, out.obs)
        assert act.shape == (2, 3, 4) and torch.isfinite(act).all(), name
        assert act.abs().max() <= 1.0


def test_displacement_is_paper_law_at_rest():
    # At rest in the slots with a hovering leader, the law commands nothing.
    scen = make_scenario()
    out = Simulator(scen).reset(1)
    act = DisplacementController(scen)(out.meas, out.obs)
    assert torch.allclose(act, torch.zeros_like(act), atol=1e-6)


def _meas(link_up: bool, nbr_rel, nbr_offset, nbr_vel, nbr_index, ego_vel=(0.3, 0.0, 0.0)):
    """One follower at slot (0, 1, 0) behind the leader, the given sensed neighbours."""
    from resform.simulation.observation import Measurements

    M = max(len(nbr_rel), 1)
    pad = [(0.0, 0.0, 0.0)] * (M - len(nbr_rel))
    t = lambda x: torch.tensor(x, dtype=torch.float32)  # noqa: E731
    return Measurements(
        ego_vel=t([[ego_vel]]), link_up=torch.tensor([[link_up]]),
        leader_rel=t([[(0.2, 1.1, 0.0)]]) if link_up else t([[(0.0, 0.0, 0.0)]]),
        leader_vel=t([[(1.0, 0.0, 0.0)]]) if link_up else t([[(0.0, 0.0, 0.0)]]),
        leader_acc=t([[(0.0, 0.0, 0.0)]]),
        nbr_rel=t([[list(nbr_rel) + pad]]), nbr_vel=t([[list(nbr_vel) + pad]]),
        nbr_offset=t([[list(nbr_offset) + pad]]),
        nbr_mask=torch.tensor([[[True] * len(nbr_rel) + [False] * len(pad)]]),
        nbr_index=torch.tensor([[list(nbr_index) + [-1] * len(pad)]]),
        offsets=t([(0.0, 1.0, 0.0)]))


def test_nbr_displacement_toy_cases():
    scen = load_scenario("circle")
    nbr = CLASSICAL["nbr-displacement"](scen)
    disp = DisplacementController(scen)
    # linked: exactly the displacement law
    m = _meas(True, [(0.5, 0.0, 0.0)], [(0.5, 0.0, 0.0)], [(1.0, 0.0, 0.0)], [2])
    torch.testing.assert_close(nbr.acceleration(m), disp.acceleration(m))
    # jammed, the leader among the neighbours: the slot error it gives is the true one
    # (p_i - p_1 = (0.2, 1.1, 0) -> error (0.2, 0.1, 0)), its velocity the leader's
    m = _meas(False, [(-0.2, -1.1, 0.0)], [(0.0, -1.0, 0.0)], [(1.0, 0.0, 0.0)], [0])
    err, v1 = torch.tensor([0.2, 0.1, 0.0]), torch.tensor([1.0, 0.0, 0.0])
    want = -nbr.kv * (torch.tensor([0.3, 0.0, 0.0]) - v1) - nbr.kp * err
    torch.testing.assert_close(nbr.acceleration(m)[0, 0], want)
    # jammed, two neighbours on their slots with one 0.1 m off: the mean of their estimates
    m = _meas(False, [(0.5, 0.0, 0.0), (0.0, 1.0, 0.0)], [(0.5, 0.0, 0.0), (0.0, 1.1, 0.0)],
              [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0)], [3, 5])
    err = torch.tensor([0.0, 0.05, 0.0])
    want = -nbr.kv * (torch.tensor([0.3, 0.0, 0.0]) - torch.tensor([0.5, 0.5, 0.0])) - nbr.kp * err
    torch.testing.assert_close(nbr.acceleration(m)[0, 0], want)
    # jammed and alone: it coasts (zero acceleration, the velocity command is its own)
    m = _meas(False, [], [], [], [])
    assert torch.equal(nbr.acceleration(m), torch.zeros(1, 1, 3))
    act = nbr(m)
    torch.testing.assert_close(act[0, 0, :3], torch.tensor([0.3, 0.0, 0.0]) / scen.dynamics.v_max)


def test_nbr_displacement_on_the_paper_missions():
    """The issue-13 numbers (10 episodes, seed 3): precise where the jammed follower keeps a
    neighbour; on the Circle better than the paper's naive displacement law."""
    got = {}
    for mission in ("circle-no-attack", "circle"):
        scen = load_scenario(mission)
        roll = run_episodes(scen, CLASSICAL["nbr-displacement"](scen), "nbr", 10, seed=3)
        got[mission] = roll.summary()["formation_error"]
    assert abs(got["circle-no-attack"] - 0.019) < 0.002, got
    assert abs(got["circle"] - 0.077) < 0.005, got
    disp = run_episodes(load_scenario("circle"), DisplacementController(load_scenario("circle")),
                        "displacement", 10, seed=3).summary()["formation_error"]
    assert got["circle"] < 0.7 * disp, (got, disp)
