"""``scripts/robustness_columns.py``: the table's cell counts on a toy matrix whose answer
is known, ties within ``--tie`` counted for the first column listed."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _columns(monkeypatch, capsys, files, *args) -> list[str]:  # noqa: ANN001
    spec = importlib.util.spec_from_file_location(
        "robustness_columns", ROOT / "scripts" / "robustness_columns.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr(sys, "argv", ["robustness_columns", *map(str, files), *args])
    assert mod.main() == 0
    return capsys.readouterr().out.strip().splitlines()[-2:]


def test_a_float_rounding_difference_is_a_tie(tmp_path, monkeypatch, capsys):
    def row(ctrl: str, value: float, ef: float, cr: float = 0.0) -> dict:
        return {"controller": ctrl, "axis": "dos-range", "value": value,
                "formation_error": ef, "collision_rate": cr}

    # cell 3: b is 0.3 um below a (a tie); cell 4: b 0.2 mm below (a win unless --tie
    # 1e-3); cell 6: b lower but colliding
    rows = [row("a", 3.0, 0.1000000), row("b", 3.0, 0.0999997),
            row("a", 4.0, 0.1000), row("b", 4.0, 0.0998),
            row("a", 6.0, 0.2000), row("b", 6.0, 0.1000, cr=0.02)]
    f = tmp_path / "r.json"
    f.write_text(json.dumps(rows))
    lowest, safe = _columns(monkeypatch, capsys, [f], "--controllers", "a,b")
    assert lowest.endswith("Lowest e_f: a 1, b 2")
    assert safe.endswith("a 2, b 1, none 0")
    lowest, _ = _columns(monkeypatch, capsys, [f], "--controllers", "a,b", "--tie", "1e-3")
    assert lowest.endswith("Lowest e_f: a 2, b 1")
    lowest, _ = _columns(monkeypatch, capsys, [f], "--controllers", "a,b", "--tie", "0")
    assert lowest.endswith("Lowest e_f: a 0, b 3")
