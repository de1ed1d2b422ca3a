"""`run --executor ray` when a batch kills its worker every time (killed for memory, a crash).

Ray Data retries a task whose worker died, and an actor pool's task, without
limit by default, so one such batch used to hang the run forever, printing a
raylet warning per attempt. Now it is retried ``max_retries`` times and the
stage fails with one line naming the setting; nothing is committed.

Own module: its Ray instance starts its workers with ``CAPTION_CRASH_AFTER=0``
(tests/caption_plugin.py: the caption backend exits its process on its first
call), which must not reach the other Ray tests' workers.
"""

from __future__ import annotations

import logging
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pipeline.errors import StageError
from pipeline.executors import make_executor, ray_available

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not ray_available(), reason="ray is not installed (pip install 'hyperdcm-pipe[ray]')"),
    pytest.mark.filterwarnings("ignore::DeprecationWarning:ray"),
]

#: how long a test may take before it counts as the old hang
HANG_S = 150


@pytest.fixture(scope="module")
def crashing_workers() -> Iterator[Any]:
    import ray

    ray.init(
        num_cpus=1, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
        runtime_env={"env_vars": {"CAPTION_CRASH_AFTER": "0"}},
    )  # fmt: skip
    try:
        yield ray
    finally:
        ray.shutdown()


class Hang(Exception):
    pass


@pytest.mark.parametrize("compute", ["tasks", "actors"])
def test_a_batch_that_kills_every_worker_fails_the_stage(tmp_path: Path, crashing_workers: Any, compute: str) -> None:
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    # one chunk and no retry: one worker death each, so the test costs one Ray worker start, not four. Ray's own
    # default retries without end, so the run still hangs (the old behaviour) unless the setting reaches Ray
    images = [jpeg(synthetic_scene(i)) for i in range(3)]
    extra = f"\n[stages.caption]\nshard_size = 3\n[executor.ray.stages.caption]\ncompute = '{compute}'\nmax_retries = 0\n"
    root = project(tmp_path, images, extra)
    r = runner(root)
    plan = r.plan("caption")

    def hang(*_: Any) -> None:
        raise Hang()

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(HANG_S)
    try:
        with pytest.raises(StageError) as err:
            r.run(plan, executor=make_executor("ray", r.config.config.executor, r.registry.names))
    except Hang:
        pytest.fail(f"the run was still retrying the batch after {HANG_S}s")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    msg = str(err.value)
    assert msg.startswith("caption: a Ray worker died running a batch, also on its 0 retries (executor.ray.stages.caption.max_retries)"), msg
    assert "\n" not in msg
    after = runner(root).plan("caption")
    assert after.nodes[-1].status != "HIT"  # nothing committed: a rerun builds the entry
