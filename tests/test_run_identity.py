"""A stored run is reused when its id matches, so what a seed draws must not change under the same id.

The run id hashes the run's inputs and settings and ``TRAINER_VERSION``, not
the code that turns a seed into samples, goal masks, view shifts and replay
draws (``training/samples.py``, the trainer's per-epoch streams, the
methods' buffers). A change there would give other runs under the ids of
stored ones, which `train` and the study then read back as if this code had
trained them. This test pins those draws: a short run's step trace
(``HYPERDCM_TRAIN_TRACE``: every step's samples, goal masks, view shifts and
replayed samples) over fixed synthetic recordings, digested, against the
digest recorded for the current ``TRAINER_VERSION``. The draws are integers
from NumPy's generators, so the digest is the same on every machine.

When it fails because the draws changed on purpose: bump ``TRAINER_VERSION``
(training/run_dir.py), which gives every run a new id, and record the new
digest under it. When the inputs changed (the fixture recordings, decode),
record the new digest under the same version: those changes reach the run
id already, through the input keys.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from tests.conftest import TINY_POLICY, decoded_project, run_cli
from training.run_dir import TRAINER_VERSION

#: TRAINER_VERSION -> the digest of the trace below
TRACE_DIGESTS = {"2": "e36e46616475ea6e902a53bca20fe3a23be0c8be396637fcac1f349225967c1b"}


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    project = decoded_project(tmp_path_factory.mktemp("identity"), ("A", "B"), first_move_s=20.0, last_move_s=15.0)
    out = tmp_path_factory.mktemp("trace")
    args = ["train", "--method", "tiny-er", "--scenes", "A,B", "--epochs-per-scene", "2", "--seed", "3", "--set", "train.eval_cases=4"]
    for s in [*TINY_POLICY, "policy.yaw_augment_px=2", "policy.goal_mask_prob=0.5"]:
        args += ["--set", s]
    run_cli(args, project, check=True, HYPERDCM_TRAIN_TRACE=str(out))
    return [json.loads(line) for line in (out / "rank-0.jsonl").read_text().splitlines()]


def test_a_seed_draws_what_it_drew_under_this_trainer_version(trace: list[dict]) -> None:
    # the trace covers every stream: both stages and epochs, replay after the first step, masks and shifts
    assert {(t["stage"], t["epoch"]) for t in trace} == {(0, 0), (0, 1), (1, 0), (1, 1)}
    assert any(t["replay"] for t in trace) and all(t["shifts"] is not None for t in trace)
    assert any(any(t["goal_mask"]) for t in trace) and any(not all(t["goal_mask"]) for t in trace)
    digest = hashlib.sha256(json.dumps(trace, sort_keys=True).encode()).hexdigest()
    assert digest == TRACE_DIGESTS.get(TRAINER_VERSION), (
        f"a seed now draws other samples, goal masks, view shifts or replay than runs stored under TRAINER_VERSION "
        f"{TRAINER_VERSION} did (trace digest {digest}): if the draws changed on purpose, bump TRAINER_VERSION in "
        f"training/run_dir.py and record the digest under it in TRACE_DIGESTS; if only this test's inputs changed, "
        f"record it under the current version (see the module docstring)"
    )
