"""Each extension point is one table: a method, a caption backend and a recording format are each a
new module (tests/ext_*.py) plus the one registration line marked below, and are then usable."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest

from tests.caption_plugin import jpeg, synthetic_scene


def test_a_method_is_its_module_and_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from continual import registry
    from continual.base import ContinualConfig
    from reporting.collect import load_study
    from reporting.tables import table_one
    from study.plan import demo_plan
    from tests.ext_method import PlainFineTuning
    from tests import test_report

    monkeypatch.setitem(registry.METHODS, PlainFineTuning.spec.id, PlainFineTuning)  # the registration line

    # the trainer builds it and its run id holds only the settings it declares
    method = registry.make_method("ext-plain", ContinualConfig(), seed=0)
    assert method.name == "ext-plain" and not method.uses_replay
    assert ContinualConfig().for_method(method.config_fields) == {"lwf_lambda": 0.3}
    # the study trains it in Table I's runs, after the paper's methods; it has no memory, so no sweep
    plan = demo_plan()
    assert plan.methods[-1] == "ext-plain" and plan.methods[:-1] == ("joint", "none", "ewc", "si", "lwf", "tiny-er", "visfeat", "euc", "hyp")
    assert "ext-plain" not in plan.sweep_methods
    assert {j.method for j in plan.main_jobs()} >= {"ext-plain"}
    # the report gives it a Table I row under the label it declares, after the paper's rows
    monkeypatch.setitem(test_report.BASE, "ext-plain", test_report.BASE["none"])  # its synthetic SR numbers
    monkeypatch.setitem(test_report.DELTA, "ext-plain", 0.0)
    for method_id in ("none", "ext-plain"):
        test_report._write_run(tmp_path / "runs", method_id, 0, {s: [] for s in test_report.SCENES})
    rows = table_one(load_study([tmp_path / "runs"])).rows
    assert [r.group.label for r in rows] == ["NoMaD-CL (No Replay)", "Plain fine-tuning (extension test)"]


def test_a_caption_backend_is_its_module_and_one_line() -> None:
    from stages.caption.stage import CaptionStage, work_schema
    from tests.ext_caption_backend import BACKEND

    stage = CaptionStage.with_backends(BACKEND)()  # the registration line (a project plugin's STAGE_SPECS names such a class)

    config = stage.config_model.model_validate({"backend": "constant", "constant": {"sentence": "a lime plant is on a table."}})
    assert config.keyed_dump() == {"backend": "constant", "constant": {"sentence": "a lime plant is on a table."}}
    # `config show` and the docs describe the choice from the table: the new row is in its help
    assert stage.config_model.model_fields["backend"].description.endswith(", vllm (vLLM via ray.data.llm), or constant.")
    assert stage.key_extras(config) == {} and stage.distributed(config) and stage.chunk_rows(config, None) == config.shard_size
    state = stage.setup(config, {})
    frame = jpeg(synthetic_scene(0))
    out = stage.process(state, pa.RecordBatch.from_pydict({"image_sha256": ["d0"], "image": [frame]}, schema=work_schema()))
    stage.teardown(state)
    assert out.to_pylist() == [{"image_sha256": "d0", "caption": "a lime plant is on a table.", "ok": True, "rejected": False, "served_model": None}]  # no server: no served model
    # the built-in backends are untouched
    assert CaptionStage.config_model.model_validate({}).backend == "heuristic"
    with pytest.raises(ValueError, match="constant"):
        CaptionStage.config_model.model_validate({"backend": "constant"})


def test_a_recording_format_is_its_module_and_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from stages.decode.sources import FORMATS
    from tests import ext_recording_format as extrec
    from tests.fixtures.decode_run import decode

    monkeypatch.setitem(FORMATS, "extrec", "tests.ext_recording_format")  # the registration line

    # a robot driving 0.25 m per frame along x, one frame per 0.25 s
    frames = [(0.25 * i, 0.0, 0.0, jpeg(synthetic_scene(i))) for i in range(12)]
    path = extrec.write(tmp_path / "drive.extrec", frames)
    rows = decode(path).table.to_pylist()  # decode.format = "auto": found by the table's detection
    assert [(r["frame"], r["x"], r["y"]) for r in rows] == [(i, 0.25 * i, 0.0) for i in range(12)]
    assert {(r["orig_width"], r["orig_height"]) for r in rows} == {(96, 72)}  # its JPEGs, decoded
    # and decode.format names it
    assert [r["x"] for r in decode(path, format="extrec").table.to_pylist()] == [0.25 * i for i in range(12)]
