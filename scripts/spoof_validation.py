"""The spoofing guard's threshold, chosen on the validation set only (issue 14).

Flies each controller behind :class:`resform.control.spoofing.SpoofGuard` at each
threshold, and without it, on the twelve ``val-XX`` scenarios at the protocol's validation
seed and episode count (:mod:`resform.evaluation.compare`), and prints the validation
mean e_f, the two spoofing scenarios' e_f, and the mean detection and false-alarm rates.
The threshold with the lowest validation mean is the one to use; none at all is a
candidate too.

    python scripts/spoof_validation.py --controllers pred-displacement,gat
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from resform.control.spoofing import SpoofGuard
from resform.evaluation.compare import EPISODES, VALIDATION_SEED
from resform.evaluation.controllers import make_controller
from resform.evaluation.rollout import run_episodes
from resform.simulation.scenario import VALIDATION_SCENARIOS, load_scenario

SPOOFED = ("val-05", "val-10")  # the validation scenarios with a spoofer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="pred-displacement,gat")
    ap.add_argument("--thresholds", default="0.2,0.3,0.5,1.0", help="metres")
    args = ap.parse_args()
    torch.set_num_threads(1)
    scens = [load_scenario(v) for v in VALIDATION_SCENARIOS]
    print("| controller | threshold (m) | validation mean e_f | " + " | ".join(SPOOFED)
          + " | detection | false alarms |")
    print("| --- | --- | --- |" + " --- |" * len(SPOOFED) + " --- | --- |")
    for name in args.controllers.split(","):
        for th in [None, *(float(x) for x in args.thresholds.split(","))]:
            ef, det, fa = {}, [], []
            for s in scens:
                ctrl = make_controller(name, s)
                if th is not None:
                    ctrl = SpoofGuard(ctrl, s.dt, th)
                summ = run_episodes(s, ctrl, name, EPISODES, VALIDATION_SEED).summary()
                ef[s.name] = summ["formation_error"]
                rates = summ.get("spoof_detection") or {}
                if rates.get("detection_rate") is not None:
                    det.append(rates["detection_rate"])
                if rates.get("false_alarm_rate") is not None:
                    fa.append(rates["false_alarm_rate"])
            fmt = lambda x: f"{np.mean(x):.3f}" if x else "-"  # noqa: E731
            print(f"| {name} | {'none' if th is None else th} | {np.mean(list(ef.values())):.3f}"
                  " | " + " | ".join(f"{ef[v]:.3f}" for v in SPOOFED)
                  + f" | {fmt(det)} | {fmt(fa)} |", flush=True)


if __name__ == "__main__":
    main()
