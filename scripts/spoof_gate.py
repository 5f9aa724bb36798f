"""Spoofing without a sensed leader: what perfect detection would buy, and an innovation gate.

A measurement, not a controller of the package (``docs/design.md``, "Spoofing where no
follower senses the leader"). Three parts, each printing e_f (m) per scenario:

* ``oracle``: ``relay-ahead`` on the matrix's spoof cells as it is, and with every spoofed
  link handed to it as jammed, using the simulator's own spoof flag (no controller can
  know it: the best any detector could do with this law behind it);
* ``validation`` / ``cells``: ``relay-ahead`` behind an *innovation gate*: a follower whose
  link was up the step before rejects a link sample farther than ``SPOOF_THRESHOLD``
  (0.3 m) from its own prediction (its last accepted estimate, relayed as ``relay-ahead``
  relays and dead-reckoned one step), for at most ``SPOOF_HORIZON`` (10 s) in a row.
  ``--mode jam`` hands a rejected link to the law as jammed (its memory carries it);
  ``--mode replace`` keeps the link up with the prediction's position and velocity.
  Both constants are the spoof guard's, chosen on the validation set earlier; nothing
  here is fitted.
  ``--arm`` says when a follower's gate may reject at all: ``always`` (the gate above);
  ``leader``, only after a link sample it verified against the leader sensed by range
  (the spoof guard's exact residual below ``SPOOF_THRESHOLD``); ``neighbours``, that or a
  sample whose slot error agrees with its neighbours' view ``e_nbr`` within the threshold.
  Unarmed, a follower takes its link as ``relay-ahead`` does, so a forgery already on at
  its first sample cannot lock the truth out (docs/design.md, "An armed gate").
  ``takeoff``: armed from the start, with the gate's prediction started from the leader's
  true state before take-off (where the ground station puts every drone before the
  flight: motion capture, or a surveyed pad), so a forgery on at the first sample is the
  jump (docs/design.md, "The gate armed before take-off").

    python scripts/spoof_gate.py oracle
    python scripts/spoof_gate.py validation --mode jam [--arm leader|neighbours|takeoff]
    python scripts/spoof_gate.py cells --mode jam [--axes spoof-bias,spoof-ramp,...]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from array_api_compat import array_namespace

from resform.control.classical import neighbour_slot_error
from resform.control.spoofing import SPOOF_HORIZON, SPOOF_THRESHOLD, as_jammed, leader_residual
from resform.evaluation.compare import VALIDATION_SCENARIOS, VALIDATION_SEED
from resform.evaluation.controllers import make_controller
from resform.evaluation.robustness import build_cells
from resform.evaluation.rollout import Simulator, run_episodes
from resform.simulation import memory
from resform.simulation.observation import policy_observation
from resform.simulation.scenario import load_scenario, validate_scenario_dict

SPOOF_AXES = "spoof-bias,spoof-ramp,spoof-replay"


class InnovationGate:
    """``inner`` behind the gate of the module docstring; ``suspected`` [B, F] as the
    spoof guard reports it."""

    def __init__(self, inner, dt: float, mode: str, arm: str = "always") -> None:
        self.inner, self.dt, self.mode, self.arm = inner, dt, mode, arm
        self.reset()

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()
        self.mem = self.prev = self.since = self.suspected = self.armed = None
        self.truth = None

    def takeoff(self, truth) -> None:
        """The leader's true state before take-off (``Measurements`` with the true
        ``leader_rel`` / ``leader_vel`` / ``leader_acc`` and the link up): ``--arm
        takeoff``'s start."""
        self.truth = truth

    def __call__(self, meas, obs=None):
        xp = array_namespace(meas.ego_vel)
        if self.mem is None or self.mem.rel.shape != meas.leader_rel.shape:
            self.mem, self.prev = None, xp.zeros_like(meas.link_up)
            self.since = xp.zeros(meas.link_up.shape, dtype=meas.ego_vel.dtype)
            self.armed = xp.full(meas.link_up.shape, self.arm in ("always", "takeoff"))
            if self.arm == "takeoff":
                if self.truth is None:
                    raise ValueError("--arm takeoff needs the state before take-off "
                                     "(InnovationGate.takeoff)")
                self.mem = memory.update(None, self.truth, self.dt)
                self.prev = ~xp.zeros_like(meas.link_up)
        pred = memory.update(self.mem, as_jammed(meas, ~xp.zeros_like(meas.link_up)), self.dt)
        gap = xp.linalg.vector_norm(meas.leader_rel - pred.rel, axis=-1)
        flag = (meas.link_up & self.prev & pred.known & (gap > SPOOF_THRESHOLD)
                & (self.since < SPOOF_HORIZON) & self.armed)
        if self.arm in ("leader", "neighbours"):
            res, sees_leader = leader_residual(meas)
            verified = sees_leader & (res < SPOOF_THRESHOLD)
            if self.arm == "neighbours":
                e_nbr, has = neighbour_slot_error(meas)
                gap_nbr = xp.linalg.vector_norm(meas.leader_rel - meas.offsets - e_nbr, axis=-1)
                verified = verified | (has & (gap_nbr < SPOOF_THRESHOLD))
            self.armed = self.armed | (meas.link_up & ~flag & verified)
        self.since = xp.where(flag, self.since + self.dt, xp.zeros_like(self.since))
        if self.mode == "jam":
            gated = as_jammed(meas, flag)
        else:
            f3 = flag[..., None]
            gated = meas._replace(leader_rel=xp.where(f3, pred.rel, meas.leader_rel),
                                  leader_vel=xp.where(f3, pred.vel, meas.leader_vel))
        self.mem = memory.relay(memory.update(self.mem, gated, self.dt), gated, trust="sensed")
        self.prev, self.suspected = meas.link_up, flag
        return self.inner(gated, policy_observation(gated))


def _cell_scenarios(axes: str):
    return [(c.name, validate_scenario_dict(c.scenario, name=c.scenario["name"]))
            for c in build_cells(axes.split(","))]


def _ef(scen, seed: int, gate: str | None, arm: str = "always") -> float:
    if arm == "takeoff" and gate is not None:
        return _takeoff_ef(scen, seed, gate)
    ctrl = make_controller("relay-ahead", scen, None)
    if gate is not None:
        ctrl = InnovationGate(ctrl, scen.dt, gate, arm)
    return run_episodes(scen, ctrl, "relay-ahead", episodes=10, seed=seed).summary()[
        "formation_error"]


def _takeoff_ef(scen, seed: int, mode: str) -> float:
    """``relay-ahead`` behind the gate armed before take-off: the true leader state at the
    spawn (at rest) starts every follower's prediction."""
    ctrl = InnovationGate(make_controller("relay-ahead", scen, None), scen.dt, mode, "takeoff")
    sim = Simulator(scen, seed=seed)
    out = sim.reset(10)
    ctrl.reset()
    pos, vel = out.state.pos, out.state.vel
    truth = out.meas._replace(
        leader_rel=pos[:, 1:] - pos[:, :1], leader_vel=vel[:, :1].expand_as(vel[:, 1:]),
        leader_acc=torch.zeros_like(vel[:, 1:]), link_up=torch.ones_like(out.meas.link_up))
    ctrl.takeoff(truth)
    errors = []
    for _ in range(scen.episode_steps):
        out = sim.step(out.state, ctrl(out.meas, out.obs))
        errors.append(out.metrics["formation_error"].numpy())
    return float(np.mean(errors))


def _oracle_ef(scen, seed: int) -> float:
    ctrl = make_controller("relay-ahead", scen, None)
    sim = Simulator(scen, seed=seed)
    out = sim.reset(10)
    ctrl.reset()
    spoofed = out.metrics["spoofed"]
    errors = []
    for _ in range(scen.episode_steps):
        meas = as_jammed(out.meas, spoofed)  # the simulator's flag for this observation
        out = sim.step(out.state, ctrl(meas, policy_observation(meas)))
        spoofed = out.metrics["spoofed"]
        errors.append(out.metrics["formation_error"].numpy())
    return float(np.mean(errors))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=("oracle", "validation", "cells"))
    ap.add_argument("--mode", choices=("jam", "replace"), default="jam")
    ap.add_argument("--axes", default=SPOOF_AXES)
    ap.add_argument("--arm", choices=("always", "leader", "neighbours", "takeoff"),
                    default="always")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.part == "oracle":
        for name, scen in _cell_scenarios(args.axes):
            print(f"{name:24s} relay-ahead {_ef(scen, 0, None):.4f}  "
                  f"spoofed links as jammed {_oracle_ef(scen, 0):.4f}", flush=True)
    elif args.part == "validation":
        plain, gated = [], []
        for v in VALIDATION_SCENARIOS:
            scen = load_scenario(v)
            plain.append(_ef(scen, VALIDATION_SEED, None))
            gated.append(_ef(scen, VALIDATION_SEED, args.mode, args.arm))
            print(f"{v:8s} relay-ahead {plain[-1]:.4f}  gate ({args.mode}, arm {args.arm}) "
                  f"{gated[-1]:.4f}", flush=True)
        print(f"validation mean: relay-ahead {np.mean(plain):.4f}  gate {np.mean(gated):.4f}")
    else:
        for name, scen in _cell_scenarios(args.axes):
            print(f"{name:24s} relay-ahead {_ef(scen, 0, None):.4f}  "
                  f"gate ({args.mode}, arm {args.arm}) {_ef(scen, 0, args.mode, args.arm):.4f}",
                  flush=True)


if __name__ == "__main__":
    main()
