"""``train.ema_per_stage``: the weights' EMA restarts at each stage, so a stage's evaluated weights average that stage alone.

Off (the default, as one NoMaD training runs it) the EMA goes on through the run: its step count,
which sets its decay, is the run's, and the weights before the stage keep a share of the average.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.conftest import TINY_POLICY, decoded_project, run_cli


@pytest.fixture(scope="module")
def project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return decoded_project(tmp_path_factory.mktemp("ema"), ("A", "B"), first_move_s=20.0, last_move_s=15.0)


def _train(project: Path, *extra: str) -> Path:
    args = ["train", "--method", "none", "--scenes", "A,B", "--epochs-per-scene", "2", "--set", "train.eval_cases=4"]
    for s in [*TINY_POLICY, *extra]:
        args += ["--set", s]
    done = run_cli(args, project, check=True)
    line = next(l for l in done.stdout.splitlines() if l.startswith("run "))
    return Path(line.split()[3])


def test_the_ema_restarts_at_each_stage_only_when_asked(project: Path) -> None:
    from training.checkpoint import load_checkpoint

    steps = {}
    for label, extra in (("through", ()), ("per stage", ("train.ema_per_stage=true",))):
        run = _train(project, *extra)
        rows = pq.read_table(run / "results.parquet").to_pylist()
        per_stage = {int(r["stage"]): int(r["stage_steps"]) for r in rows}
        ema = load_checkpoint(run / "checkpoints" / "stage-02-B.pt")["ema"]
        steps[label] = (int(ema["optimization_step"]), per_stage)
        spec = json.loads((run / "run.json").read_text())["spec"]["train"]
        assert ("ema_per_stage" in spec) == bool(extra)  # off, the run keeps the id it had before the option
    through, (per_stage_steps, counts) = steps["through"][0], steps["per stage"]
    assert through == counts[1] + counts[2]  # one average over the whole run
    assert per_stage_steps == counts[2]  # restarted when stage 2 began
