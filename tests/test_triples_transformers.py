"""The transformers triples backend on tiny causal LMs the test builds: batching, decoding, retries."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("transformers")

from pipeline.errors import ConfigError  # noqa: E402
from stages.triples.backends.hf import HFTripleBackend  # noqa: E402
from stages.triples.config import HFTriplesConfig  # noqa: E402
from tests.caption_plugin import build, jpeg, project, save_tiny_llava, save_tiny_lm, synthetic_scene  # noqa: E402

CAPTIONS = ["a red chair is left of an orange table.", "a lamp is near the door and a bin is behind it.", "the view shows a wall and the floor.", "a car"]


@pytest.fixture(scope="module")
def lm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_lm(tmp_path_factory.mktemp("tiny-lm"))


@pytest.fixture(scope="module")
def tuple_lm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Greedy decoding always says token 0, which spells a triple."""
    return save_tiny_lm(tmp_path_factory.mktemp("tuple-lm"), first_tokens=["(chair,Ġon,Ġtable)"], constant=True)


def test_random_lm_output_is_unreadable_retried_once_and_flagged(lm: Path) -> None:
    cfg = HFTriplesConfig(model=str(lm), batch_size=8, max_new_tokens=5, device="cpu")
    backend = HFTripleBackend(cfg, max_triples=16)
    results = backend.triples_batch(CAPTIONS)
    assert [(r.triples, r.parsed, r.ok) for r in results] == [([], False, True)] * 4
    assert backend.generate_calls == 2  # one batch, one retry batch
    info = backend.describe_info()
    assert info["retried"] == 4 and info["unparsed"] == 4 and info["chat_template"] is True
    # greedy batched decoding = one prompt at a time (left padding is masked out)
    one = HFTripleBackend(cfg.model_copy(update={"batch_size": 1}), max_triples=16)
    texts = [[{"role": "user", "content": c}] for c in CAPTIONS]
    assert one._complete(texts) == backend._complete(texts)
    assert len(set(backend._complete(texts))) > 1


def test_chat_template_kwargs_reach_the_template(lm: Path) -> None:
    conv = [{"role": "user", "content": "hi"}]
    off = HFTripleBackend(HFTriplesConfig(model=str(lm), device="cpu"), 8)._text(conv)
    on = HFTripleBackend(HFTriplesConfig(model=str(lm), device="cpu", chat_template_kwargs={}), 8)._text(conv)
    assert off.endswith("<|im_start|>assistant\n<think>\n\n</think>\n\n") and on.endswith("<|im_start|>assistant\n")


def test_stage_with_a_model_that_answers_a_triple(tuple_lm: Path, tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(4)]
    toml = (
        f'\n[stages.triples]\nbackend = "transformers"\n[stages.triples.transformers]\nmodel = "{tuple_lm}"\n'
        'max_new_tokens = 3\ndevice = "cpu"\n'
    )
    built = build(project(tmp_path, images, toml), "triples")
    caps = built["caption"].rows
    rows = built["triples"].rows
    assert len(rows) == 4 and all(r["parsed"] for r in rows)
    assert all(r["triples"] == [{"subject": "chair", "predicate": "on", "object": "table"}] for r in rows)
    rep = built["triples"].manifest["report"]
    assert rep["counters"]["distinct_captions"] == len({c["caption"] for c in caps})
    assert rep["counters"]["unparsed"] == 0 and rep["info"]["retried"] == 0
    assert rep["info"]["model"] == str(tuple_lm)


def test_an_image_model_is_not_a_causal_lm(tmp_path: Path) -> None:
    vlm = save_tiny_llava(tmp_path / "vlm")
    with pytest.raises(ConfigError, match=r"stages\.triples\.transformers\.model: .* is a 'llava' model.*causal language"):
        HFTripleBackend(HFTriplesConfig(model=str(vlm)), 8)


def test_an_answer_longer_than_max_new_tokens_can_give_is_no_answer(tmp_path: Path) -> None:
    # greedy decoding repeats a 200-character token: 4 tokens give 800 characters, over 4 x 32
    long_lm = save_tiny_lm(tmp_path / "long-lm", first_tokens=["(" + "x" * 199], constant=True)
    backend = HFTripleBackend(HFTriplesConfig(model=str(long_lm), max_new_tokens=4, device="cpu"), max_triples=16)
    results = backend.triples_batch(CAPTIONS[:2])
    assert [(r.triples, r.parsed, r.ok) for r in results] == [([], False, False)] * 2  # failed, not "no relations"
    assert backend.generate_calls == 2  # asked once more, refused again
    info = backend.describe_info()
    assert info["refused_answers"] == 4 and info["no_answer"] == 2
    assert info["last_error"] == (
        "the answer has 800 characters, more than stages.triples.transformers.max_new_tokens = 4 tokens can give (32 characters each)"
    )


def test_a_model_whose_answers_never_parse_is_a_warning_of_the_stage(lm: Path, tmp_path: Path) -> None:
    images = [jpeg(synthetic_scene(i)) for i in range(3)]
    toml = f'\n[stages.triples]\nbackend = "transformers"\n[stages.triples.transformers]\nmodel = "{lm}"\nmax_new_tokens = 5\ndevice = "cpu"\n'
    built = build(project(tmp_path, images, toml), "triples")
    rows = built["triples"].rows
    rep = built["triples"].manifest["report"]
    unread = sum(1 for r in rows if not r["parsed"])
    assert unread == len(rows) and rep["counters"]["unparsed"] == unread  # the random model never answers triples
    assert rep["info"]["quality"]["unparsed_fraction"] == 1.0
    assert any(f"{unread} of {unread} (100%) answers that could not be read as triples" in w for w in rep["warnings"])


def test_a_folder_without_tokenizer_files_or_with_damaged_weights_is_a_config_error(lm: Path, tmp_path: Path) -> None:
    import shutil

    bare = shutil.copytree(lm, tmp_path / "no-tokenizer")
    for p in bare.glob("tokenizer*"):
        p.unlink()  # transformers then builds an empty tokenizer that turns every prompt into zero tokens
    with pytest.raises(ConfigError, match=r"stages\.triples\.transformers\.model: .* has no usable tokenizer"):
        HFTripleBackend(HFTriplesConfig(model=str(bare), device="cpu"), 8)
    cut = shutil.copytree(lm, tmp_path / "cut-weights")
    weights = next(cut.glob("*.safetensors"))
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])  # an interrupted copy
    with pytest.raises(ConfigError, match=r"stages\.triples\.transformers\.model: the weights in .* cannot be read"):
        HFTripleBackend(HFTriplesConfig(model=str(cut), device="cpu"), 8)
