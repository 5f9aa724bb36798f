"""Name -> controller, for the evaluation CLI and the table.

Classical controllers are built from the scenario; learned ones (``gat``, ``ppo``,
``sac``) are loaded from a policy directory when the learning package provides them.
``guard-<name>`` is any of them behind the spoofing check of
:mod:`resform.control.spoofing` (``guard-gat``, ``guard-pred-displacement``, ...).
``ahead-<name>`` flies a controller whose backbone is ``relay-sensed``'s law (the shipped
``gat-dr``, or ``relay-sensed`` itself) with ``relay-ahead``'s law in its place
(:class:`resform.control.classical.AheadController`). ``sep-<name>`` is any of them with a
push away from sensed neighbours closer than twice the collision distance
(:mod:`resform.control.separation`; also flown: ``policy.source = "sep-<name>"``).
"""

from __future__ import annotations

from pathlib import Path

from resform.control.classical import CLASSICAL, AheadController, RelaySensedController
from resform.control.separation import SEP, Separated
from resform.control.spoofing import SpoofGuard
from resform.evaluation.rollout import Controller
from resform.simulation.scenario import Scenario

CLASSICAL_NAMES = ("distance", "displacement", "angle")
LEARNED_NAMES = ("ppo", "sac", "gat")
#: Shipped learned controllers beyond the paper's table: issue 14's general policy, and the
#: GAT whose leader memory is relayed between followers (``gat-relay-tilt30``'s pick).
GENERAL_NAMES = ("gat-dr", "gat-relay")
#: Learning-free controllers beyond the paper's three (not in its table; ``--controllers``).
EXTRA_CLASSICAL = ("nbr-displacement", "pred-displacement", "relay-displacement",
                   "relay-reference", "relay-sensed", "relay-ahead", "relay-keep", "relay-reach",
                   "relay-judge")
#: The displacement law on a learned link estimator (resform.learning.estimator).
ESTIMATOR_NAMES = ("est-displacement",)
#: ``GUARD + name``: controller ``name`` behind the spoofing guard.
GUARD = "guard-"
#: ``AHEAD + name``: controller ``name``, on ``relay-sensed``'s law, on ``relay-ahead``'s.
AHEAD = "ahead-"
DISPLAY = {"distance": "Distance", "displacement": "Displacement", "angle": "Angle",
           "nbr-displacement": "Nbr-displacement", "pred-displacement": "Pred-displacement",
           "relay-displacement": "Relay-displacement", "relay-reference": "Relay-reference",
           "relay-sensed": "Relay-sensed", "relay-ahead": "Relay-ahead", "relay-keep": "Relay-keep",
           "relay-reach": "Relay-reach", "relay-judge": "Relay-judge",
           "est-displacement": "Est-displacement",
           "ppo": "PPO", "sac": "SAC", "gat": "GAT", "gat-dr": "GAT-DR",
           "gat-relay": "GAT-relay", "policy": "Policy"}


class UnknownControllerError(ValueError):
    """The controller name is not known or its weights are not available."""


def flies_relay_sensed_law(ctrl: Controller) -> bool:
    """Whether ``ctrl``'s action is ``relay-sensed``'s law (plus, for a policy, a learned
    correction) with the scenario's own law constants, so that
    :class:`~resform.control.classical.AheadController` may swap that law for
    ``relay-ahead``'s: ``relay-sensed`` itself, or a residual policy on the
    velocity-reference law fed exactly ``relay-sensed``'s inputs (``memory_source =
    "relay-sensed-law"``, ``residual_source = "memory"``), refreshed at every step
    (``law_refresh``) with each scenario's constants (``law_per_scenario``)."""
    if type(ctrl) is RelaySensedController:
        return True
    actor = getattr(ctrl, "actor", None)
    return (actor is not None and getattr(actor, "residual", 0.0) > 0
            and getattr(ctrl, "memory_source", "") == "relay-sensed-law"
            and actor.residual_law == "reference" and actor.residual_source == "memory"
            and bool(getattr(ctrl, "law_refresh", False)) and ctrl.law is not None)


def available_controllers(general: bool = False) -> list[str]:
    """Controllers usable right now, in the paper's column order; with ``general`` also
    the shipped general policy (``GENERAL_NAMES``), which is not a column of the paper."""
    names = list(CLASSICAL_NAMES)
    try:
        from resform.learning.policies import shipped_policy_names
    except ImportError:
        return names
    shipped = set(shipped_policy_names())
    extra = GENERAL_NAMES if general else ()
    return names + [n for n in (*LEARNED_NAMES, *extra) if n in shipped]


def make_controller(name: str, scenario: Scenario, policy_dir: str | Path | None = None
                    ) -> Controller:
    """Build controller ``name`` for ``scenario`` (``policy_dir`` for a user's own run)."""
    if name.startswith(SEP):
        return Separated(make_controller(name[len(SEP):], scenario, policy_dir), scenario)
    if name.startswith(GUARD):
        return SpoofGuard(make_controller(name[len(GUARD):], scenario, policy_dir), scenario.dt)
    if name.startswith(AHEAD):
        inner = make_controller(name[len(AHEAD):], scenario, policy_dir)
        if not flies_relay_sensed_law(inner):
            raise UnknownControllerError(
                f"controller '{name}': '{name[len(AHEAD):]}' does not fly relay-sensed's law "
                "(ahead-<name> needs relay-sensed, or a residual policy on memory_source "
                "'relay-sensed-law' with residual_law 'reference', residual_source 'memory', "
                "law_refresh and law_per_scenario, such as gat-dr)")
        return AheadController(inner, scenario)
    if name in CLASSICAL:
        return CLASSICAL[name](scenario)
    if name in ESTIMATOR_NAMES:
        try:
            from resform.learning.estimator import EstimatorDisplacementController
        except ImportError as exc:
            raise UnknownControllerError(
                f"controller '{name}' needs the learning package, which is not available"
            ) from exc
        return EstimatorDisplacementController(scenario, policy_dir)
    if name in LEARNED_NAMES or name in GENERAL_NAMES or policy_dir is not None:
        try:
            from resform.learning.policies import load_policy_controller
        except ImportError as exc:
            raise UnknownControllerError(
                f"controller '{name}' needs the learning package, which is not available"
            ) from exc
        return load_policy_controller(name, scenario, policy_dir)
    raise UnknownControllerError(
        f"unknown controller '{name}' (known: "
        f"{', '.join(CLASSICAL_NAMES + EXTRA_CLASSICAL + ESTIMATOR_NAMES + LEARNED_NAMES)}, "
        f"{', '.join(GENERAL_NAMES)}, {GUARD}<any of them>, {SEP}<any of them>, or "
        f"{AHEAD}gat-dr / "
        f"{AHEAD}relay-sensed)")


def check_controllers(names: list[str], scenario: Scenario,
                      policy_dirs: dict[str, str] | None = None) -> None:
    """Build every controller once on ``scenario`` before a long grid of runs, so that an
    unknown name or an unreadable policy fails at once, naming it, and not after the runs
    before it (``UnknownControllerError``, or the checkpoint's error)."""
    for name in names:
        make_controller(name, scenario, (policy_dirs or {}).get(name))
