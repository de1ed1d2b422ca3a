"""Plugin stages and helpers for the caption/triples tests (this module holds no tests itself).

A project lists ``plugins = ["tests.caption_plugin"]`` to get:

* ``decode``: a stand-in source stage that reads a Parquet file of frames
  (FRAMES schema) instead of a robot recording, so caption tests need no
  simulator or decoder;
* ``caption``: the real :class:`~stages.caption.stage.CaptionStage` whose
  backend is wrapped to log every image it captions to ``$CAPTION_CALLS_LOG``
  and to kill the process (``os._exit``, as abrupt as SIGKILL) after
  ``$CAPTION_CRASH_AFTER`` backend calls;
* ``triples``: the real stage.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.stage import Stage, StageConfig, StageContext
from schemas.frames import FRAMES
from stages.caption.config import CaptionConfig
from stages.caption.stage import CaptionStage


class ParquetFramesConfig(StageConfig):
    pass


class ParquetFramesStage(Stage[ParquetFramesConfig]):
    name = "decode"
    version = "test-1"
    config_model = ParquetFramesConfig
    output = FRAMES

    def run(self, ctx: StageContext[ParquetFramesConfig]) -> Iterator[pa.RecordBatch]:
        assert ctx.source is not None
        yield from pq.read_table(ctx.source.path).cast(FRAMES.arrow).to_batches(max_chunksize=64)


class _LoggedBackend:
    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.calls = 0

    def caption_batch(self, images: list[bytes]) -> list[str | None]:
        crash_after = int(os.environ.get("CAPTION_CRASH_AFTER", "-1"))
        if self.calls == crash_after:
            os._exit(9)
        self.calls += 1
        log = os.environ.get("CAPTION_CALLS_LOG")
        if log:
            with open(log, "a") as f:
                for b in images:
                    f.write(hashlib.sha256(b).hexdigest() + "\n")
        return self.inner.caption_batch(images)

    def describe_info(self) -> dict[str, Any]:
        return self.inner.describe_info()

    def close(self) -> None:
        self.inner.close()


class LoggedCaptionStage(CaptionStage):
    def make_backend(self, config: CaptionConfig) -> Any:
        return _LoggedBackend(super().make_backend(config))


STAGE_SPECS = {
    "decode": "tests.caption_plugin:ParquetFramesStage",
    "caption": "tests.caption_plugin:LoggedCaptionStage",
    "triples": "stages.triples.stage:TriplesStage",
}


# ---------------------------------------------------------------- helpers
def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    assert ok
    return buf.tobytes()


def synthetic_scene(seed: int, w: int = 96, h: int = 72) -> np.ndarray:
    """A grey room with one to three saturated boxes of palette hues (RGB)."""
    import colorsys

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = (200, 198, 190)  # wall
    img[h // 2 :] = (120, 120, 125)  # floor
    for _ in range(int(rng.integers(1, 4))):
        hue = float(rng.choice([0, 30, 60, 120, 180, 240, 300]))
        r, g, b = colorsys.hsv_to_rgb(hue / 360.0, 0.85, 0.9)
        x0 = int(rng.integers(0, w - 20))
        y0 = int(rng.integers(h // 4, h - 20))
        img[y0 : y0 + int(rng.integers(10, 20)), x0 : x0 + int(rng.integers(8, 20))] = (r * 255, g * 255, b * 255)
    return img


def frames_table(images: Sequence[bytes], recording: str = "rec0", per_trajectory: int = 1000) -> pa.Table:
    n = len(images)
    return pa.table(
        {
            "scene": ["A"] * n,
            "recording": [recording] * n,
            "trajectory": [i // per_trajectory for i in range(n)],
            "frame": [i % per_trajectory for i in range(n)],
            "timestamp_ns": [i * 250_000_000 for i in range(n)],
            "image": list(images),
            "width": [96] * n,
            "height": [72] * n,
            "orig_width": [96] * n,
            "orig_height": [72] * n,
            "x": [0.1 * i for i in range(n)],
            "y": [0.0] * n,
            "yaw": [0.0] * n,
            "split": ["train"] * n,
        },
        schema=FRAMES.arrow,
    )


def write_frames(path: Path, images: Sequence[bytes]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(frames_table(images), path)
    return path


PROJECT = """\
[project]
name = "caption-test"
plugins = ["tests.caption_plugin"]

[scenes.A]
recordings = ["data/a.parquet"]
"""


def project(root: Path, images: Sequence[bytes], extra_toml: str = "") -> Path:
    """A project in ``root`` whose scene A is one Parquet recording of ``images``."""
    write_frames(root / "data" / "a.parquet", images)
    (root / "hyperdcm.toml").write_text(PROJECT + extra_toml)
    return root


def runner(root: Path, overrides: Sequence[str] = ()):  # type: ignore[no-untyped-def]
    """An in-process runner over the project in ``root`` (plugin stages registered)."""
    from pipeline.config import load_config
    from pipeline.registry import load_registry
    from pipeline.runner import make_runner
    from stages import default_registry

    registry = load_registry(default_registry(), ["tests.caption_plugin"])
    return make_runner(load_config(root / "hyperdcm.toml", tuple(overrides), registry.names), registry)


def build(root: Path, target: str = "triples", overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Plan and run ``target``; returns {stage: plan node} (status as planned, entry after the run)."""
    r = runner(root, overrides)
    plan = r.plan(target)
    planned = {n.stage: (n.status, n.reason) for n in plan.nodes}
    r.run(plan)
    return {n.stage: _Built(n, *planned[n.stage]) for n in plan.nodes}


class _Built:
    def __init__(self, node: Any, status: str, reason: str) -> None:
        self.node = node
        self.status = status  # before the run
        self.reason = reason
        self.key = node.key

    @property
    def rows(self) -> list[dict[str, Any]]:
        return self.node.entry.read().to_pylist()

    @property
    def manifest(self) -> dict[str, Any]:
        return self.node.entry.manifest


# ------------------------------------------------------- tiny HF models
def tiny_text_config(tok: Any, **overrides: Any) -> dict[str, Any]:
    """A two-layer 32-d decoder's settings over ``tok`` (ChatML's end and pad tokens), shared by the tiny models."""
    return {
        "vocab_size": len(tok),
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "num_key_value_heads": 1,
        "max_position_embeddings": 4096,
        "eos_token_id": tok.convert_tokens_to_ids("<|im_end|>"),
        "pad_token_id": tok.convert_tokens_to_ids("<|endoftext|>"),
        "bos_token_id": None,
        "initializer_range": 0.3,
        **overrides,
    }


def tiny_vision_config(**extra: Any) -> dict[str, Any]:
    """A one-layer 32x32 vision tower's settings, shared by the tiny VLMs the tests build."""
    return {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 1,
        "num_attention_heads": 2,
        "image_size": 32,
        "patch_size": 8,
        **extra,
    }


WORDS = (
    "a an the red orange yellow lime green blue cyan violet magenta rose azure chair table lamp plant tree bench "
    "bin shelf car sofa door crate is are left right of on in front behind next to near view shows wall floor "
    "sky ground and describe image scene objects caption triples relation json array subject predicate object"
).split()
QWEN_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m.role }}\n"
    "{% if m.content is string %}{{ m.content }}{% else %}{% for c in m.content %}"
    "{% if c.type == 'image' %}<image>{% elif c.type == 'text' %}{{ c.text }}{% endif %}{% endfor %}{% endif %}"
    "<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n"
    "{% if enable_thinking is defined and not enable_thinking %}<think>\n\n</think>\n\n{% endif %}{% endif %}"
)
SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<image>", "<think>", "</think>"]


def tiny_tokenizer(first_tokens: Sequence[str] = ()):  # type: ignore[no-untyped-def]
    """A byte-level BPE tokenizer (the kind Qwen and Llama 3 use) trained offline on a few
    words, with a Qwen-style chat template. ``first_tokens`` (byte-level spelling, 'Ġ' for a
    space) get the lowest ids, id 0 first."""
    import json

    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tk = Tokenizer(models.BPE())
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        special_tokens=SPECIALS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tk.train_from_iterator([" ".join(WORDS)] * 3, trainer)
    if first_tokens:
        spec = json.loads(tk.to_str())
        shift = len(first_tokens)
        spec["model"]["vocab"] = {
            **{t: i for i, t in enumerate(first_tokens)},
            **{t: i + shift for t, i in spec["model"]["vocab"].items()},
        }
        for added in spec["added_tokens"]:
            added["id"] += shift
        tk = Tokenizer.from_str(json.dumps(spec))
    tok = PreTrainedTokenizerFast(
        tokenizer_object=tk, pad_token="<|endoftext|>", eos_token="<|im_end|>", additional_special_tokens=SPECIALS
    )
    tok.chat_template = QWEN_TEMPLATE
    return tok


def save_tiny_llava(path: Path, seed: int = 0, first_tokens: Sequence[str] = (), constant: bool = False) -> Path:
    """A randomly initialised LLaVA (CLIP vision tower + Llama) with its processor: an
    image-text-to-text model that loads with AutoModelForImageTextToText/AutoProcessor.
    ``first_tokens`` as for :func:`tiny_tokenizer`; ``constant`` zeroes the output layer,
    so every logit is 0 and greedy decoding repeats token id 0."""
    import torch
    from transformers import CLIPImageProcessor, LlavaConfig, LlavaForConditionalGeneration, LlavaProcessor

    tok = tiny_tokenizer(first_tokens)
    ids = {s: tok.convert_tokens_to_ids(s) for s in SPECIALS}
    image_proc = CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    proc = LlavaProcessor(
        image_processor=image_proc,
        tokenizer=tok,
        chat_template=QWEN_TEMPLATE,
        patch_size=8,
        vision_feature_select_strategy="default",
        image_token="<image>",
        num_additional_image_tokens=1,
    )
    config = LlavaConfig(
        # large random weights (initializer_range 0.3): the image visibly steers the output
        text_config=tiny_text_config(tok, model_type="llama", max_position_embeddings=256),
        vision_config=tiny_vision_config(model_type="clip_vision_model", projection_dim=32, initializer_range=0.3),
        image_token_id=ids["<image>"],
        vision_feature_layer=-1,
    )
    torch.manual_seed(seed)
    model = LlavaForConditionalGeneration(config)
    if constant:
        with torch.no_grad():
            model.get_output_embeddings().weight.zero_()
    model.save_pretrained(path)
    proc.save_pretrained(path)
    return path


def save_tiny_lm(path: Path, seed: int = 0, first_tokens: Sequence[str] = (), constant: bool = False) -> Path:
    """A randomly initialised tiny Qwen2 causal LM with the tiny tokenizer (it loads as the
    real Qwen2Tokenizer). ``constant`` zeroes the final norm, so every logit is 0 and greedy
    decoding repeats token id 0."""
    import torch
    from transformers import Qwen2Config, Qwen2ForCausalLM

    tok = tiny_tokenizer(first_tokens)
    config = Qwen2Config(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=512,
        eos_token_id=tok.convert_tokens_to_ids("<|im_end|>"),
        pad_token_id=tok.convert_tokens_to_ids("<|endoftext|>"),
        bos_token_id=None,
        tie_word_embeddings=False,
        initializer_range=0.3,  # large random weights: different prompts, visibly different answers
    )
    torch.manual_seed(seed)
    model = Qwen2ForCausalLM(config)
    if constant:
        with torch.no_grad():
            model.model.norm.weight.zero_()
    model.save_pretrained(path)
    tok.save_pretrained(path)
    return path
