"""The benchmark scripts run (their figures are printed, never asserted: brief)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):  # noqa: ANN202
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("policy", ["relay-ahead", "relay-reach", "relay-judge",
                                    "sep-relay-reach"])
def test_flight_latency_runs_every_law_kind(tmp_path: Path, policy: str) -> None:
    """A few ticks of ``flight_latency.py`` with a plain law and the two keeping laws that
    need the sensing range (which the script once failed to pass), and one with the
    separation push (``sep-<name>``, loaded as ``resform fly`` loads it): it exits 0 and
    writes finite percentiles."""
    out = tmp_path / "lat.json"
    assert _load("flight_latency").main(["--ticks", "30", "--warmup", "5", "--policy", policy,
                                         "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert math.isfinite(figures["p99_ms"]) and figures["p99_ms"] > 0
