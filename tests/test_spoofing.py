"""Spoofing detection (issue 14): the jump test, the neighbours' arbitration, the leader
check, the guard, and the detection metrics of a rollout."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from resform.control import spoofing
from resform.control.classical import DisplacementController
from resform.evaluation.controllers import make_controller
from resform.evaluation.robustness import build_cells, cell_row
from resform.evaluation.rollout import run_episodes
from resform.simulation.observation import Measurements, policy_observation
from resform.simulation.scenario import load_scenario, validate_scenario_dict

DT = 0.02
SLOT = np.array([0.0, 1.0, 0.0], np.float32)  # p*_1i of the one follower


def _sample(t: float, bias=(0.0, 0.0, 0.0), link_up: bool = True, neighbour: str = "none"):
    """One follower riding rigidly with a leader on a 2 m circle at 1 rad/s, in its slot
    (p_i - p_1 = SLOT); the link's relative position minus ``bias`` (a spoofer's). The
    neighbour: ``none``, ``follower`` (a follower in its own slot 0.5 m away), ``leader``
    (the leader sensed by range)."""
    c, s = np.cos(t), np.sin(t)
    v1 = np.array([[[-2.0 * s, 2.0 * c, 0.0]]], np.float32)
    a1 = np.array([[[-2.0 * c, -2.0 * s, 0.0]]], np.float32)
    on = float(link_up)
    rel = (SLOT - np.asarray(bias, np.float32))[None, None] * on
    nbr_off = {"follower": [0.5, 0.0, 0.0], "leader": [0.0, -1.0, 0.0]}.get(neighbour)
    has = nbr_off is not None
    off = np.array(nbr_off if has else [0.0, 0.0, 0.0], np.float32)[None, None, None]
    return Measurements(
        ego_vel=v1, link_up=np.array([[link_up]]), leader_rel=rel.astype(np.float32),
        leader_vel=v1 * on, leader_acc=a1 * on, nbr_rel=off.copy(), nbr_vel=v1[:, :, None],
        nbr_offset=off, nbr_mask=np.array([[[has]]]),
        nbr_index=np.array([[[0 if neighbour == "leader" else (2 if has else -1)]]]),
        offsets=SLOT[None])


def _flags(detector: spoofing.SpoofDetector, samples) -> list[bool]:
    return [bool(detector(m)[0, 0]) for m in samples]


def test_an_honest_link_on_a_turn_is_never_suspected():
    det = spoofing.SpoofDetector(DT)
    assert not any(_flags(det, [_sample(k * DT, neighbour="follower") for k in range(500)]))


def test_a_spoofers_onset_is_suspected_until_its_end():
    """Known answer: a 0.5 m bias from step 10 to step 60, no neighbour to ask: the onset
    raises the bias estimate, the end (the opposite jump) clears it."""
    b = (0.4, -0.3, 0.0)
    samples = [_sample(k * DT, b if 10 <= k < 60 else (0, 0, 0)) for k in range(100)]
    flags = _flags(spoofing.SpoofDetector(DT), samples)
    assert flags == [10 <= k < 60 for k in range(100)]


def test_the_neighbours_say_which_jump_ends_a_spoof():
    """A spoofer on from the first sample leaves no onset. Where the follower leaves it,
    the link jumps back to the truth: with a neighbour that holds its slot, the jump goes
    towards the neighbours' view and clears; with none, it reads as an onset (the limit
    the docs state)."""
    b = (0.5, 0.0, 0.0)
    for neighbour, expected in (("follower", False), ("none", True)):
        samples = [_sample(k * DT, b if k < 20 else (0, 0, 0), neighbour=neighbour)
                   for k in range(40)]
        flags = _flags(spoofing.SpoofDetector(DT), samples)
        assert not any(flags[:20]) and all(f == expected for f in flags[20:]), neighbour


def test_a_link_back_from_a_jamming_is_believed_and_an_estimate_expires():
    b = (0.5, 0.0, 0.0)
    # jammed over steps 10-19; the link returns biased: no step before it to compare with
    samples = [_sample(k * DT, b if k >= 20 else (0, 0, 0), link_up=not 10 <= k < 20)
               for k in range(40)]
    assert not any(_flags(spoofing.SpoofDetector(DT), samples))
    # a spoof that never ends is suspected for `horizon` seconds after its onset, then not
    det = spoofing.SpoofDetector(DT, horizon=0.51)
    flags = _flags(det, [_sample(k * DT, b if k >= 5 else (0, 0, 0)) for k in range(60)])
    assert flags == [5 <= k <= 5 + 25 for k in range(60)]


def test_the_sensed_leader_is_an_exact_check():
    det = spoofing.SpoofDetector(DT)
    honest = _sample(0.0, neighbour="leader")
    assert not bool(det(honest)[0, 0])
    res, defined = spoofing.leader_residual(_sample(0.0, (0.0, 0.4, 0.0), neighbour="leader"))
    assert bool(defined[0, 0]) and float(res[0, 0]) == pytest.approx(0.4, abs=1e-6)
    assert bool(spoofing.SpoofDetector(DT)(_sample(0.0, (0.0, 0.4, 0.0),
                                                   neighbour="leader"))[0, 0])


def test_numpy_and_torch_agree():
    b = (0.4, -0.3, 0.0)
    samples = [_sample(k * DT, b if 10 <= k < 30 else (0, 0, 0), neighbour="follower")
               for k in range(40)]
    as_torch = [Measurements(*(None if x is None else torch.as_tensor(x) for x in m))
                for m in samples]
    assert (_flags(spoofing.SpoofDetector(DT), samples)
            == _flags(spoofing.SpoofDetector(DT), as_torch))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="threshold"):
        spoofing.SpoofDetector(DT, threshold=0.0)
    with pytest.raises(ValueError, match="horizon"):
        spoofing.SpoofDetector(DT, horizon=float("nan"))


def test_the_guard_hands_a_suspected_follower_a_jammed_link():
    """Known answer: behind the guard, the displacement law on a suspected follower acts
    exactly as on a jammed one (blanked leader data), and on an honest one as without it."""
    scen = load_scenario("circle")
    law = DisplacementController(scen)
    guard = spoofing.SpoofGuard(DisplacementController(scen), DT)
    raw = [_sample(k * DT, (0.5, 0, 0) if k >= 3 else (0, 0, 0)) for k in range(5)]
    samples = [Measurements(*(None if x is None else torch.as_tensor(x) for x in m))
               for m in raw]
    for k, m in enumerate(samples):
        act = guard(m, policy_observation(m))
        want = law(spoofing.as_jammed(m, torch.tensor([[k >= 3]])))
        torch.testing.assert_close(act, want)
        assert bool(guard.suspected[0, 0]) == (k >= 3)
    jammed = spoofing.as_jammed(samples[4], torch.tensor([[True]]))
    assert not bool(jammed.link_up[0, 0]) and float(jammed.leader_rel.abs().sum()) == 0.0


def test_a_guarded_rollout_reports_detection_and_others_do_not():
    cell = next(c for c in build_cells(quick=True) if c.axis == "spoof-bias")
    scen = validate_scenario_dict({**cell.scenario, "episode_steps": 150},
                                  name=cell.scenario["name"])
    guarded = run_episodes(scen, make_controller("guard-displacement", scen), "g",
                           episodes=2, seed=3)
    det = guarded.summary()["spoof_detection"]
    assert guarded.spoofed.any()
    for key in ("detection_rate", "false_alarm_rate"):
        assert det[key] is None or 0.0 <= det[key] <= 1.0
    row = cell_row(guarded, cell)
    assert row["detection_rate"] == det["detection_rate"]
    plain = run_episodes(scen, make_controller("displacement", scen), "d", episodes=2, seed=3)
    assert "spoof_detection" not in plain.summary() and "detection_rate" not in cell_row(
        plain, cell)
