"""The Ray Tune runner of ``resform sweep --ray`` (imported only with ``--ray``).

Each unfinished trial is one Tune trial of a function trainable that calls
:func:`resform.learning.sweep.run_trial` on the trial's run directory and reports its
summary row once (``tune.report``); Tune places the trials on the cluster (1 CPU each, or
the config's ``threads``) and a callback on the driver writes ``summary.json`` as trials
start and finish. Tune's own experiment state (``DIR/tune/``) is scratch: it is cleared at
every start, because the run directories are what a rerun resumes from (never
``Tuner.restore``). The run directories must be on a filesystem every node sees.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from resform.learning.sweep import Trial, run_trial, summary_row
from resform.ray_support import ray_session


def _trainable(config: dict[str, Any], trials: dict[str, Trial]) -> None:
    from ray import tune

    row = run_trial(trials[config["trial"]], progress=False)
    tune.report({"sweep_row": json.dumps(row)})


def run_tune(out: str | Path, trials: Sequence[Trial],
             on_row: Callable[[dict[str, Any]], None], address: str) -> None:
    """Run ``trials`` as Ray Tune trials on ``address`` (``local``: a local instance)."""
    with ray_session(address):
        from ray import tune

        by_name = {t.name: t for t in trials}
        cpus = {t.name: max(1, int(t.config.get("threads", 0))) for t in trials}

        class _Rows(tune.Callback):
            def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any
                               ) -> None:
                on_row(summary_row(by_name[trial.config["trial"]], "running"))

            def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict,
                                **info: Any) -> None:
                if "sweep_row" in result:
                    on_row(json.loads(result["sweep_row"]))

            def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any
                               ) -> None:
                err = trial.get_error() if hasattr(trial, "get_error") else None
                on_row(summary_row(by_name[trial.config["trial"]], "failed",
                                   f"the trial's Ray worker failed: {err}"))

        scratch = Path(out).resolve() / "tune"
        shutil.rmtree(scratch, ignore_errors=True)
        trainable = tune.with_resources(tune.with_parameters(_trainable, trials=by_name),
                                        lambda config: {"cpu": cpus[config["trial"]]})
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search([t.name for t in trials])},
            tune_config=tune.TuneConfig(trial_name_creator=lambda tr: tr.config["trial"],
                                        trial_dirname_creator=lambda tr: tr.config["trial"]),
            run_config=tune.RunConfig(name="sweep", storage_path=str(scratch), verbose=0,
                                      callbacks=[_Rows()],
                                      failure_config=tune.FailureConfig(max_failures=0)),
        )
        tuner.fit()
