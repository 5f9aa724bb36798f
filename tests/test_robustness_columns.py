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


def test_robustness_merge_replaces_cells_in_place_and_refuses_new_ones(tmp_path, monkeypatch):
    """``scripts/robustness_merge.py --cells``: the newer file's (controller, cell) rows
    replace the older ones where they stand, every other row is kept as it was, and a row
    the older file lacks is refused (nothing written)."""
    import pytest

    from resform.evaluation.robustness import AXES

    spec = importlib.util.spec_from_file_location(
        "robustness_merge", ROOT / "scripts" / "robustness_merge.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    axis = next(a for a in AXES if a.name == "rate-limit")

    def row(ctrl: str, value: float, ef: float) -> dict:
        return {"controller": ctrl, "axis": "rate-limit", "value": value, "scenario": "s",
                "formation_error": ef, "collision_rate": 0.0, "attacked_fraction": 0.1,
                "spoofed_fraction": 0.0, "linked_error": ef, "jammed_error": ef,
                "episodes": 10, "seed": 0}

    old = [row(c, v, 1.0) for c in ("a", "b") for v in axis.values]
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "new.json").write_text(json.dumps([row("b", 2.0, 0.07)]))
    out = tmp_path / "out"
    monkeypatch.setattr(sys, "argv", ["m", str(tmp_path / "old.json"),
                                      str(tmp_path / "new.json"), "--cells", "--out", str(out)])
    assert mod.main() == 0
    merged = json.loads((out / "robustness.json").read_text())
    assert [(r["controller"], r["value"]) for r in merged] == [(r["controller"], r["value"])
                                                               for r in old]
    changed = [r for r, o in zip(merged, old, strict=True) if r != o]
    assert [(r["controller"], r["value"], r["formation_error"]) for r in changed] == [
        ("b", 2.0, 0.07)]
    (tmp_path / "new.json").write_text(json.dumps([row("c", 2.0, 0.07)]))
    refused = tmp_path / "refused"
    monkeypatch.setattr(sys, "argv", ["m", str(tmp_path / "old.json"),
                                      str(tmp_path / "new.json"), "--cells", "--out",
                                      str(refused)])
    with pytest.raises(SystemExit, match="replaces rows only"):
        mod.main()
    assert not refused.exists()  # nothing written
