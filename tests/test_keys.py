"""Keys are stable across processes and change exactly where the config changes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pipeline.keys import canonical_json, entry_key
from tests.conftest import cli_env


def test_canonical_json_ignores_order_and_int_float_spelling() -> None:
    a = {"b": [1, 2.0, {"y": 1, "x": 2}], "a": 3.0}
    b = {"a": 3, "b": [1, 2, {"x": 2, "y": 1}]}
    assert canonical_json(a) == canonical_json(b) == '{"a":3,"b":[1,2,{"x":2,"y":1}]}'


def test_non_finite_values_are_refused() -> None:
    with pytest.raises(ValueError, match="not finite"):
        canonical_json({"x": float("nan")})


def _keys_in_subprocess(toy_project, hash_seed: str) -> dict[str, str]:
    script = (
        "import json, sys\n"
        "from pipeline.config import load_config\n"
        "from pipeline.registry import load_registry\n"
        "from pipeline.runner import make_runner\n"
        "from stages import default_registry\n"
        "r = load_registry(default_registry(), ['tests.toy_stages'])\n"
        f"cfg = load_config(__import__('pathlib').Path({str(toy_project / 'hyperdcm.toml')!r}), (), r.names)\n"
        "plan = make_runner(cfg, r).plan('toy')\n"
        "print(json.dumps({n.label: n.key for n in plan.nodes}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], env=cli_env(PYTHONHASHSEED=hash_seed), capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def test_same_key_in_separate_processes(toy_project) -> None:
    k1 = _keys_in_subprocess(toy_project, "1")
    k2 = _keys_in_subprocess(toy_project, "4242")
    assert k1 == k2
    assert len(set(k1.values())) == len(k1) == 9  # 3 recordings x 3 stages, all distinct


def test_middle_stage_change_moves_it_and_descendants_only(toy_runner) -> None:
    base = {n.label: n.key for n in toy_runner().plan("toy").nodes}
    changed = {n.label: n.key for n in toy_runner(("stages.squares.offset=5",)).plan("toy").nodes}
    for label in base:
        if label.startswith("numbers"):
            assert changed[label] == base[label], label
        else:
            assert changed[label] != base[label], label


def test_key_covers_each_ingredient() -> None:
    ref = dict(stage="s", code_version="1", config={"a": 1}, schema_version=1, input_keys={"u": "k"}, source_digest=None)
    base = entry_key(**ref)
    for field, value in [
        ("stage", "t"),
        ("code_version", "2"),
        ("config", {"a": 2}),
        ("schema_version", 2),
        ("input_keys", {"u": "j"}),
        ("source_digest", "d"),
    ]:
        assert entry_key(**{**ref, field: value}) != base, field


def test_unkeyed_settings_do_not_move_keys(toy_runner) -> None:
    base = {n.label: n.key for n in toy_runner().plan("toy").nodes}
    chunked = {n.label: n.key for n in toy_runner(("numbers.batch_rows=7", "numbers.sleep_per_batch_s=0.5")).plan("toy").nodes}
    scaled = {n.label: n.key for n in toy_runner(("numbers.scale=2",)).plan("toy").nodes}
    assert chunked == base
    assert all(scaled[k] != base[k] for k in base)
