"""Update the ``config.json`` of training runs made before the lean core (issue 10).

The lean core removed the options that docs/design.md measured and refuted; a run made
before it records them. When every removed option is at its no-op value (the run trained
exactly as it would today) this drops them, renames the ``mlp`` encoder to ``flatten``,
records ``algo``, and checks the result with today's config; the original is kept beside
it as ``config.json.pre-lean``. A run that used a removed option at another value is left
untouched and named: it resumes only at the commit that has the option.

    .venv/bin/python scripts/upgrade_run_config.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from resform.learning.config import PRE_LEAN_COMMIT, config_to_dict, saved_config_from_dict

#: Each removed option with the value that made it a no-op.
REMOVED_NO_OP = {
    "mode_grad": "sum", "adv_norm": "batch", "attack_start": 0.0, "attack_ramp": 0.0,
    "encoder_lr_scale": 1.0, "critic_encoder": "", "input_init": "joint",
    "norm_groups": "axis", "encoder_dim": 0, "jammed_policy_loss": True, "aux_data": "all",
}


def upgrade(raw: dict) -> dict:
    """The lean-core form of a pre-lean config dict; ``ValueError`` names a removed option
    that was not at its no-op value."""
    out = dict(raw)
    for key, no_op in REMOVED_NO_OP.items():
        if key not in out:
            continue
        if out[key] != no_op or type(out[key]) is not type(no_op):
            raise ValueError(f"'{key}' = {out[key]!r} (removed; it runs at commit "
                             f"{PRE_LEAN_COMMIT})")
        del out[key]
    return config_to_dict(saved_config_from_dict(out))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    failed = 0
    for run in args.runs:
        path = run / "config.json"
        try:
            new = upgrade(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            print(f"{path}: not upgraded: {exc}", file=sys.stderr)
            failed += 1
            continue
        backup = path.with_name("config.json.pre-lean")
        if not backup.exists():
            shutil.copy2(path, backup)
        path.write_text(json.dumps(new, indent=1))
        print(f"{path}: upgraded (original in {backup.name})")
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
