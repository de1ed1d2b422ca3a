"""The transformers caption backend on a tiny, randomly initialised image-text-to-text model
that the test builds and saves: the real from_pretrained / chat template / batched generate path."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("transformers")

from pipeline.errors import BackendError, ConfigError  # noqa: E402
from stages.caption.backends.hf import HFCaptioner  # noqa: E402
from stages.caption.config import HFCaptionConfig  # noqa: E402
from tests.caption_plugin import (  # noqa: E402
    build,
    jpeg,
    project,
    runner,
    save_tiny_llava,
    save_tiny_lm,
    synthetic_scene,
)

IMAGES = [jpeg(synthetic_scene(i)) for i in range(5)]


@pytest.fixture(scope="module")
def vlm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_llava(tmp_path_factory.mktemp("tiny-llava"))


def test_batched_greedy_captions_are_deterministic_and_batch_invariant(vlm: Path) -> None:
    batched = HFCaptioner(HFCaptionConfig(model=str(vlm), batch_size=2, max_new_tokens=6, device="cpu"))
    out = batched.caption_batch(IMAGES)
    assert batched.generate_calls == 3  # 2 + 2 + 1
    assert len(out) == 5 and all(isinstance(t, str) for t in out)
    assert len({t for t in out}) > 1  # the images reach the model: captions differ
    assert all(len(t.split()) <= 6 for t in out)
    one_by_one = HFCaptioner(HFCaptionConfig(model=str(vlm), batch_size=1, max_new_tokens=6, device="cpu"))
    assert one_by_one.caption_batch(IMAGES) == out  # left padding does not change a row's result
    assert one_by_one.caption_batch([b"junk", IMAGES[0]]) == [None, out[0]]
    info = batched.describe_info()
    assert info["backend"] == "transformers" and info["model_type"] == "llava" and info["dtype"] == "float32"
    assert info["local_fingerprint"] and info["prompt"] == HFCaptionConfig().prompt


def test_stage_stores_the_models_captions(vlm: Path, tmp_path: Path) -> None:
    images = IMAGES + IMAGES[:2]  # two repeats: captioned once
    toml = f'\n[stages.caption]\nbackend = "transformers"\nshard_size = 3\n[stages.caption.transformers]\nmodel = "{vlm}"\nmax_new_tokens = 6\nbatch_size = 4\ndevice = "cpu"\n'
    built = build(project(tmp_path, images, toml), "caption")["caption"]
    expected = HFCaptioner(HFCaptionConfig(model=str(vlm), max_new_tokens=6, device="cpu")).caption_batch(images)
    assert [r["caption"] for r in built.rows] == expected
    rep = built.manifest["report"]
    assert rep["counters"]["distinct_images"] == 5 and rep["counters"]["captioned"] == 5
    assert rep["info"]["model"] == str(vlm) and rep["info"]["device"] == "cpu"


def test_loading_errors_name_the_field_and_the_fix(vlm: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"stages\.caption\.transformers\.model: local model folder .* does not exist"):
        HFCaptioner(HFCaptionConfig(model=str(tmp_path / "nope")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"no config\.json"):
        HFCaptioner(HFCaptionConfig(model=str(tmp_path / "empty")))
    lm = save_tiny_lm(tmp_path / "lm")
    with pytest.raises(ConfigError, match=r"'qwen2' model, which transformers cannot load as an image-text-to-text"):
        HFCaptioner(HFCaptionConfig(model=str(lm)))
    with pytest.raises(ConfigError, match=r"stages\.caption\.transformers\.device"):
        HFCaptioner(HFCaptionConfig(model=str(vlm), device="tpu"))


def test_unreachable_hub_model_is_a_one_line_cli_error(tmp_path: Path) -> None:
    from tests.conftest import run_cli

    root = project(tmp_path, IMAGES[:2])
    proc = run_cli(["run", "caption", "--set", "caption.backend=transformers"], root, HF_HUB_OFFLINE="1")
    err = proc.stderr.strip()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    last = err.splitlines()[-1]  # progress lines of the stages that ran come first
    assert last.startswith("error: stages.caption.transformers.model: cannot load 'Qwen/Qwen2.5-VL-3B-Instruct'"), err
    assert "hf download" in last and sum(line.startswith("error") for line in err.splitlines()) == 1


def test_an_answer_longer_than_max_new_tokens_can_give_is_a_failure_never_a_caption(tmp_path: Path) -> None:
    # every generated token is 200 characters: 3 tokens give 600, over the 3 x 32 any real vocabulary gives
    long_vlm = save_tiny_llava(tmp_path / "long-vlm", first_tokens=["x" * 200], constant=True)
    captioner = HFCaptioner(HFCaptionConfig(model=str(long_vlm), max_new_tokens=3, device="cpu"))
    assert captioner.caption_batch(IMAGES[:2]) == [None, None]
    info = captioner.describe_info()
    assert info["refused_answers"] == 2
    assert info["last_error"] == (
        "the answer has 600 characters, more than stages.caption.transformers.max_new_tokens = 3 tokens can give (32 characters each)"
    )
    # through the stage: every frame failed, so it stops (exit 10) and commits no caption entry
    toml = f'\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "{long_vlm}"\nmax_new_tokens = 3\ndevice = "cpu"\n'
    r = runner(project(tmp_path / "proj", IMAGES[:2], toml))
    plan = r.plan("caption")
    with pytest.raises(BackendError, match=r"caption: 2 of 2 distinct frames failed \(last error: the answer has 600 characters") as err:
        r.run(plan)
    assert err.value.exit_code == 10
    caption = next(n for n in plan.nodes if n.stage == "caption")
    assert r.store.get("caption", caption.key) is None


def test_damaged_weights_are_a_config_error_not_a_safetensors_traceback(vlm: Path, tmp_path: Path) -> None:
    import shutil

    cut = shutil.copytree(vlm, tmp_path / "cut")
    weights = next(cut.glob("*.safetensors"))
    weights.write_bytes(b"\0" * 64)  # overwritten: no safetensors header
    with pytest.raises(ConfigError, match=r"stages\.caption\.transformers\.model: the weights in .* cannot be read"):
        HFCaptioner(HFCaptionConfig(model=str(cut), device="cpu"))
