"""A model named by a local folder is keyed by its contents' fingerprint, not just its path."""

from __future__ import annotations

import json
from pathlib import Path

from tests.caption_plugin import jpeg, project, runner, synthetic_scene


def _caption_key(root: Path) -> str:
    (node,) = [n for n in runner(root).plan("caption").nodes if n.stage == "caption"]
    return node.key


def test_replacing_a_local_model_in_place_moves_the_key(tmp_path: Path) -> None:
    model = tmp_path / "my-vlm"
    model.mkdir()
    (model / "config.json").write_text(json.dumps({"model_type": "llava", "hidden_size": 8}))
    (model / "model.safetensors").write_bytes(b"\0" * 64)
    root = project(
        tmp_path / "proj",
        [jpeg(synthetic_scene(0))],
        f'\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "{model}"\n',
    )
    first = _caption_key(root)
    assert _caption_key(root) == first
    decode_before = {n.key for n in runner(root).plan("caption").nodes if n.stage == "decode"}
    (model / "model.safetensors").write_bytes(b"\0" * 128)  # new weights, same path
    second = _caption_key(root)
    assert second != first
    plan = runner(root).plan("caption")
    decode_keys = {n.key for n in plan.nodes if n.stage == "decode"}
    assert decode_keys == decode_before  # upstream untouched: the weights reach the caption key only
