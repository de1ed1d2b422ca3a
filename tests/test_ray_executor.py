"""`run --executor ray`: the frame-wise stages on Ray Data give the local executor's keys and rows.

The Ray tests share one local Ray instance limited to 2 CPUs (module fixture)
and are skipped, with the reason, where ray is not installed; the tests of
the missing-ray error and of the light commands run everywhere.
"""

from __future__ import annotations

import logging
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from pipeline.errors import ConfigError
from pipeline.executors import make_executor, ray_available

needs_ray = pytest.mark.skipif(
    not ray_available(), reason="ray is not installed (pip install 'hyperdcm-pipe[ray]' to run the Ray executor tests)"
)

# ray.data.llm's own pydantic-v1 validators
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:ray")

EXTRACT = ("decode", "caption", "triples", "graph", "embed", "project", "visfeat")
BATCH_STAGES = ("caption", "triples", "embed", "visfeat")

PROJECT = """\
[project]
name = "ray-test"

[scenes.B]
recordings = ["data/sim/B/*.mcap"]

# several chunks per entry, so several actors and the reassembly are exercised
[stages.embed]
batch_graphs = 16

[stages.visfeat]
batch_size = 16

[executor.ray]
num_cpus = 2

[executor.ray.stages.caption]
batch_size = 16                 # local: one shard of 256; on Ray: chunks of 16
compute = "actors"

[executor.ray.stages.triples]
batch_size = 8
compute = "tasks"

[executor.ray.stages.visfeat]
compute = "actors"
# embed: compute = "auto", i.e. tasks on CPUs
"""
COMPUTE = {"caption": "actors", "triples": "tasks", "embed": "tasks", "visfeat": "actors"}


def cli(args: list[str], cwd: Path, monkeypatch: pytest.MonkeyPatch) -> int:
    """`hyperdcm-pipe ARGS` in this process (so it joins the test's Ray instance); the exit code."""
    from cli.app import main

    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", ["hyperdcm-pipe", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    code = exc.value.code
    return 0 if code is None else int(code)


#: work items per chunk in PROJECT's settings, and the counter (None: every frame) that counts the items
CHUNKING = {"caption": (16, "distinct_images"), "triples": (8, "distinct_captions"), "embed": (16, None), "visfeat": (16, None)}


def expected_chunks(stage: str, counters: dict[str, int], frames: int) -> int:
    """How many chunks ``stage`` cuts its work into from scratch: the items it computes, ``CHUNKING``'s size at a time."""
    size, counter = CHUNKING[stage]
    items = frames if counter is None else counters[counter] - counters.get("resumed", 0)
    return -(-items // size)


def committed(root: Path, store: str) -> dict[str, Any]:
    """{stage: plan node (HIT, with its entry)} of `extract` for scene B in ``store``."""
    from pipeline.config import load_config
    from pipeline.runner import make_runner
    from pipeline.store import open_store
    from stages import default_registry

    registry = default_registry()
    cfg = load_config(root / "hyperdcm.toml", (), registry.names)
    runner = make_runner(cfg, registry, open_store(cfg.config.store, cfg.base_dir, root / store))
    plan = runner.plan("extract", ["B"])
    assert [n.status for n in plan.nodes] == ["HIT"] * len(plan.nodes), [(n.stage, n.status) for n in plan.nodes]
    return {n.stage: n for n in plan.nodes}


@pytest.fixture(scope="module")
def ray_local():  # type: ignore[no-untyped-def]
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def sim_project(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.config import SimConfig
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("rayproj")
    cfg = SimConfig(recordings_per_scene=1, trajectories_per_scene=2, leg_min_s=10.0, leg_max_s=12.0, workers=1)
    generate_dataset(root / "data" / "sim", "B", seed=0, config=cfg)
    (root / "hyperdcm.toml").write_text(PROJECT)
    return root


# ---------------------------------------------------------------- without Ray
def test_missing_ray_is_a_one_line_config_error(toy_project: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails, as where it is not installed
    assert not ray_available()
    with pytest.raises(ConfigError) as err:
        make_executor("ray")
    assert err.value.exit_code == 2
    assert cli(["run", "toy", "--scene", "A", "--executor", "ray"], toy_project, monkeypatch) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["error: --executor ray needs Ray, which is not installed here: pip install 'hyperdcm-pipe[ray]' "
                     "(or pip install 'ray[data]>=2.40,<3')"]
    # a found but broken install fails the same way when Ray starts
    from pipeline.executors.ray_executor import RayExecutor

    with pytest.raises(ConfigError, match=r"hyperdcm-pipe\[ray\]"):
        RayExecutor().start()


def test_executor_option_errors(toy_project: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["run", "toy", "--scene", "A", "--executor", "dask"], toy_project, monkeypatch) == 2
    assert "--executor 'dask': choose one of local, ray" in capsys.readouterr().err
    assert cli(["run", "toy", "--scene", "A", "--ray-address", "auto"], toy_project, monkeypatch) == 2
    assert "--ray-address needs --executor ray" in capsys.readouterr().err
    assert cli(["run", "toy", "--scene", "A", "--set", "executor.ray.stages.toy.batch_size=0"], toy_project, monkeypatch) == 2
    assert "executor.ray.stages.toy.batch_size" in capsys.readouterr().err


def test_light_commands_and_a_cached_ray_run_import_neither_ray_nor_torch(toy_project: Path) -> None:
    from tests.conftest import cli_env, run_cli

    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    probe = (
        "import sys, runpy\n"
        "for args in (['--help'], ['status'], ['cache', 'ls'], ['run', 'toy', '--scene', 'A', '--executor', 'ray']):\n"
        "    sys.argv = ['hyperdcm-pipe', *args]\n"
        "    try:\n        runpy.run_module('cli.app', run_name='__main__')\n    except SystemExit as e:\n"
        "        assert not e.code, (args, e.code)\n"
        "heavy = [m for m in ('ray', 'torch', 'transformers') if m in sys.modules]\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], cwd=toy_project, env=cli_env(), capture_output=True, text=True, timeout=120)
    if not ray_available():  # `--executor ray` is then an error, before anything runs
        assert "needs Ray" in proc.stderr
        return
    assert "HEAVY []" in proc.stderr, proc.stderr


# ---------------------------------------------------------------- on Ray
@needs_ray
def test_ray_extract_gives_the_local_keys_and_rows(sim_project: Path, ray_local: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    assert ray_local.cluster_resources()["CPU"] == 2
    assert cli(["--artifacts", "local", "run", "extract", "--scene", "B"], sim_project, monkeypatch) == 0
    assert cli(["--artifacts", "ray", "run", "extract", "--scene", "B", "--executor", "ray"], sim_project, monkeypatch) == 0
    assert ray_local.is_initialized()  # joined, not owned: the executor left the instance running

    local, remote = committed(sim_project, "local"), committed(sim_project, "ray")
    assert tuple(local) == tuple(remote) == EXTRACT
    frames = local["decode"].entry.read().num_rows
    assert frames > 0
    for stage in EXTRACT:
        a, b = local[stage], remote[stage]
        assert a.key == b.key, stage
        ta, tb = a.entry.read(), b.entry.read()
        assert ta.num_rows == tb.num_rows == frames and ta.equals(tb), stage  # one row per decoded frame
        ra, rb = a.entry.manifest["report"], b.entry.manifest["report"]
        assert ra["counters"] == rb["counters"] and ra["warnings"] == rb["warnings"], stage
        assert "executor" not in ra["info"]
        if stage in BATCH_STAGES:
            ex = rb["info"]["executor"]
            assert ex["kind"] == "ray" and ex["workers"] == 2 and ex["chunks"] == expected_chunks(stage, ra["counters"], frames), (stage, ex)
            assert ex["chunks"] > 1, (stage, ex)  # several actors and the reassembly were exercised
            assert ex["compute"] == COMPUTE[stage] and ex["process_s"] > 0
        else:
            assert "executor" not in rb["info"]
    assert local["caption"].entry.manifest["report"]["info"]["backend"] == remote["caption"].entry.manifest["report"]["info"]["backend"] == "heuristic"
    counters = remote["caption"].entry.manifest["report"]["counters"]
    assert counters["captioned"] == counters["distinct_images"] > 0  # every distinct image, once

    # a second run on Ray is all cached
    assert cli(["--artifacts", "ray", "run", "extract", "--scene", "B", "--executor", "ray"], sim_project, monkeypatch) == 0


@needs_ray
@pytest.mark.parametrize("compute", ["actors", "tasks"])
def test_user_error_on_a_ray_worker_is_one_line(sim_project: Path, ray_local: Any, compute: str) -> None:
    from pipeline.config import load_config
    from pipeline.runner import make_runner
    from pipeline.store import open_store
    from stages import default_registry

    registry = default_registry()
    cfg = load_config(
        sim_project / "hyperdcm.toml",
        ["stages.embed.num_bases=1000", f"executor.ray.stages.embed.compute={compute}"],
        registry.names,
    )
    assert cfg.config.executor.ray.stages["embed"].compute == compute
    err = sim_project / "err"
    if not err.exists() and (sim_project / "local").exists():
        shutil.copytree(sim_project / "local", err)  # upstream of embed as the local run built it: not built again
    runner = make_runner(cfg, registry, open_store(cfg.config.store, cfg.base_dir, err))  # upstream of embed: built once
    executor = make_executor("ray", cfg.config.executor, registry.names)
    with pytest.raises(ConfigError) as err:  # raised by setup() on the worker, re-raised here as itself
        runner.run(runner.plan("embed", ["B"]), executor=executor)
    # the edge-type count follows the relation vocabulary, so only its form is fixed here
    assert re.fullmatch(r"stages\.embed\.num_bases = 1000 exceeds the \d+ edge types", str(err.value)), str(err.value)


@needs_ray
def test_ray_resumes_a_local_runs_journal(tmp_path: Path, ray_local: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    from stages.caption.backends.heuristic import HeuristicCaptioner
    from stages.caption.config import HeuristicCaptionConfig
    from tests.caption_plugin import LoggedCaptionStage, jpeg, project, runner, synthetic_scene

    images = [jpeg(synthetic_scene(i)) for i in range(23)] * 2
    root = project(tmp_path, images, "\n[stages.caption]\nshard_size = 4\n[executor.ray.stages.caption]\ncompute = 'tasks'\n")
    real = LoggedCaptionStage.make_backend
    calls = {"left": 3}

    class Interrupt(Exception):
        pass

    def interrupted(self: Any, config: Any) -> Any:
        backend = real(self, config)
        inner = backend.caption_batch

        def caption_batch(batch: list[bytes]) -> list[str | None]:
            if calls["left"] == 0:
                raise Interrupt()
            calls["left"] -= 1
            return inner(batch)

        backend.caption_batch = caption_batch
        return backend

    monkeypatch.setattr(LoggedCaptionStage, "make_backend", interrupted)
    with pytest.raises(Interrupt):  # locally, after 3 shards of 4 distinct frames
        r = runner(root)
        r.run(r.plan("caption"))
    monkeypatch.setattr(LoggedCaptionStage, "make_backend", real)

    r = runner(root)
    plan = r.plan("caption")
    r.run(plan, executor=make_executor("ray", r.config.config.executor, r.registry.names))
    node = plan.nodes[-1]
    c = node.entry.manifest["report"]["counters"]
    assert (c["resumed"], c["captioned"], c["distinct_images"], c["frames"]) == (12, 11, 23, 46)
    assert node.entry.manifest["report"]["info"]["executor"]["chunks"] == 3  # the 11 missing frames, 4 a shard
    # synthetic frames without the simulator's metadata: the captioner describes them as other footage
    honest = HeuristicCaptioner(HeuristicCaptionConfig(footage="other"))
    assert [row["caption"] for row in node.entry.read().to_pylist()] == honest.caption_batch(images)


@needs_ray
def test_vllm_backends_go_through_ray_data_llm(tmp_path: Path, ray_local: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """The vLLM path up to the engine: the real ray.data.llm config and processor
    builder check our arguments; a stand-in engine answers (no vLLM or GPU here)."""
    import json

    import ray.data.llm

    import stages.llm_client.ray_vllm as ray_vllm
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(ray_vllm, "vllm_available", lambda: True)
    real_build = ray.data.llm.build_processor
    built: list[dict[str, Any]] = []

    def engine(row: dict[str, Any]) -> dict[str, Any]:
        messages = row["messages"]
        sampling = row["sampling_params"]
        assert sampling["temperature"] == 0.0
        content = messages[0]["content"]
        if isinstance(content, list):  # caption: the prompt and the frame as a data URL
            assert content[1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
            if row["idx"] == 2:
                return {"idx": row["idx"], "generated_text": "", "__inference_error__": "engine died"}
            return {"idx": row["idx"], "generated_text": " a red chair is left of an orange table. "}
        if len(messages) == 1 and "table" in content:  # triples, first try: unreadable
            return {"idx": row["idx"], "generated_text": "chair, table"}
        return {"idx": row["idx"], "generated_text": '[["chair", "left of", "table"]]'}

    def build_processor(config: Any, preprocess: Any = None, builder_kwargs: Any = None, **kw: Any) -> Any:
        real_build(config, preprocess=preprocess, builder_kwargs=builder_kwargs, **kw)  # the real API takes them
        built.append({"config": config, "builder_kwargs": builder_kwargs})
        return lambda ds: ds.map(lambda row: engine(preprocess(row)))

    monkeypatch.setattr(ray.data.llm, "build_processor", build_processor)
    images = [jpeg(synthetic_scene(i)) for i in range(5)]
    root = project(tmp_path, images, "\n[stages.caption]\nmax_failed_fraction = 0.5\n")
    models = {}
    for name, arch in (("vlm", "Qwen2_5_VLForConditionalGeneration"), ("lm", "Qwen3ForCausalLM")):
        models[name] = tmp_path / "models" / name  # local folders: building the processor reads their config
        models[name].mkdir(parents=True)
        (models[name] / "config.json").write_text(json.dumps({"model_type": "qwen3", "architectures": [arch]}))
    over = ["caption.backend=vllm", f"caption.vllm.model='{models['vlm']}'", "triples.backend=vllm",
            f"triples.vllm.model='{models['lm']}'", "triples.vllm.engine_kwargs={max_model_len=4096}"]
    r = runner(root, over)
    plan = r.plan("triples")
    r.run(plan, executor=make_executor("ray", r.config.config.executor, r.registry.names))
    nodes = {n.stage: n for n in plan.nodes}

    caps = nodes["caption"].entry.read().to_pylist()
    assert [(c["caption"], c["ok"]) for c in caps] == [("a red chair is left of an orange table.", True)] * 2 + [("", False)] + [
        ("a red chair is left of an orange table.", True)
    ] * 2
    info = nodes["caption"].entry.manifest["report"]["info"]
    assert (info["backend"], info["engine"], info["vllm_jobs"], info["vllm_failed"], info["last_error"]) == (
        "vllm", "vllm via ray.data.llm", 1, 1, "engine died"
    )
    assert "executor" not in info  # the backend distributes itself; the stage ran in the driver
    trip = nodes["triples"].entry.read().to_pylist()
    assert [t["parsed"] for t in trip] == [True, True, False, True, True]
    assert trip[0]["triples"] == [{"subject": "chair", "predicate": "left of", "object": "table"}]
    tinfo = nodes["triples"].entry.manifest["report"]["info"]
    assert (tinfo["vllm_jobs"], tinfo["retried"]) == (2, 1)  # one distinct caption: first try + the retry

    cap_cfg, trip_cfg = built[0]["config"], built[1]["config"]
    assert cap_cfg.model_source == str(models["vlm"]) and cap_cfg.should_continue_on_error
    multimodal = cap_cfg.prepare_multimodal_stage
    assert cap_cfg.engine_kwargs["dtype"] == "auto" and (multimodal["enabled"] if isinstance(multimodal, dict) else multimodal.enabled)
    assert trip_cfg.engine_kwargs["max_model_len"] == 4096
    assert built[1]["builder_kwargs"] == {"chat_template_kwargs": {"enable_thinking": False}}
    # the engine, its model (a local folder by its fingerprint), revision and dtype are keyed; its sizing is not
    assert nodes["caption"].entry.manifest["config"]["vllm"]["dtype"] == "auto"
    assert nodes["caption"].entry.manifest["extras"]
    assert "engine_kwargs" not in json.dumps(nodes["triples"].entry.manifest["config"])


@needs_ray
def test_an_unreachable_cluster_address_is_one_line_not_a_hang(tmp_path: Path) -> None:
    """`ray.init(address="host:port")` with nothing listening retries forever (and ignores SIGTERM)."""
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    probe = (
        "from pipeline.errors import ConfigError\n"
        "from pipeline.executors.ray_executor import RayExecutor\n"
        "from pipeline.executors.settings import RaySettings\n"
        f"try:\n    RayExecutor(RaySettings(address='127.0.0.1:{port}')).start()\n"
        "except ConfigError as e:\n    print('ERROR', e)\nelse:\n    print('JOINED')\n"
    )
    from tests.conftest import REPO, cli_env

    try:
        proc = subprocess.run([sys.executable, "-c", probe], cwd=REPO, env=cli_env(), capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("ray.init kept retrying an address nothing listens on")
    assert proc.stdout.strip().startswith(f"ERROR executor.ray.address = '127.0.0.1:{port}': no Ray cluster answers at 127.0.0.1:{port}"), proc.stdout + proc.stderr
    assert f"ray start --head --port {port}" in proc.stdout

    from pipeline.executors.ray_executor import check_reachable

    with pytest.raises(ConfigError, match="is not a number"):
        check_reachable("headnode:63i9")
    for left_to_ray in ("auto", "local", "ray://127.0.0.1:1"):
        check_reachable(left_to_ray)  # no probe: Ray answers these itself


@pytest.mark.parametrize("stage", ["caption", "triples"])
def test_vllm_engine_kwargs_cannot_override_keyed_settings(tmp_path: Path, stage: str) -> None:
    """engine_kwargs is not keyed and was passed to the engine after dtype/seed/revision: a dtype
    there changed the answers of an entry whose key said dtype = "auto"."""
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    root = project(tmp_path, [jpeg(synthetic_scene(0))])
    base = [f"{stage}.backend=vllm", f"{stage}.vllm.model='some/model'"]
    runner(root, [*base, f"{stage}.vllm.engine_kwargs={{max_model_len=4096}}"]).plan(stage)  # sizing stays allowed
    with pytest.raises(ConfigError) as err:
        runner(root, [*base, f"{stage}.vllm.engine_kwargs={{dtype='float16', seed=3}}"]).plan(stage)
    msg = str(err.value)
    assert f"{stage}.vllm.engine_kwargs" in msg and "dtype, seed must not be set in engine_kwargs" in msg, msg
    assert "keyed fields dtype, seed" in msg, msg


@needs_ray
def test_vllm_rows_lost_by_the_processor_count_as_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    """Before: a row ray.data.llm never returned became None (a failure) without being counted in vllm_failed."""
    import ray.data

    import stages.llm_client.ray_vllm as ray_vllm

    monkeypatch.setattr(ray_vllm, "vllm_available", lambda: True)
    monkeypatch.setattr(ray.data, "from_items", lambda items: items)  # no Ray instance: the "dataset" is the list

    class Answers:
        def __init__(self, rows: list[dict[str, Any]]) -> None:
            self.rows = rows

        def iter_rows(self) -> Any:
            return iter(self.rows)

    def processor(self: Any) -> Any:
        def run(items: list[dict[str, Any]]) -> Answers:
            rows = [{"idx": r["idx"], "generated_text": f"answer {r['idx']}"} for r in items if r["idx"] != 1]  # row 1 lost
            return Answers(rows + rows[:1])  # and row 0 twice
        return run

    monkeypatch.setattr(ray_vllm.RayVLLMClient, "_processor", processor)
    client = ray_vllm.RayVLLMClient(ray_vllm.VLLMEngineConfig(model="m"), "stages.triples.vllm", max_tokens=8)
    convs = [[{"role": "user", "content": str(i)}] for i in range(3)]
    assert client.complete_many(convs) == ["answer 0", None, "answer 2"]
    info = client.info()
    assert (info["vllm_jobs"], info["vllm_failed"]) == (1, 1)
    assert info["last_error"] == "1 of 3 rows came back from ray.data.llm without an answer"


def test_ray_address_in_the_environment_with_local_sizes_is_one_line() -> None:
    # ray.init joins RAY_ADDRESS's cluster and answers num_cpus with a ValueError traceback; an unreachable one it
    # retries forever
    # (init_kwargs, not RayExecutor.start: another test of this file may have started Ray in this process already)
    from pipeline.executors.ray_executor import init_kwargs
    from pipeline.executors.settings import RaySettings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {"RAY_ADDRESS": f"127.0.0.1:{port}"}
    with pytest.raises(ConfigError, match=r"RAY_ADDRESS='127\.0\.0\.1:\d+' joins a running Ray cluster.*executor\.ray\.num_cpus"):
        init_kwargs(RaySettings(num_cpus=2), env)
    with pytest.raises(ConfigError, match=r"RAY_ADDRESS = '127\.0\.0\.1:\d+': no Ray cluster answers.*fix RAY_ADDRESS"):
        init_kwargs(RaySettings(), env)
    assert init_kwargs(RaySettings(num_cpus=2), {})["num_cpus"] == 2  # no address: a local instance of that size

