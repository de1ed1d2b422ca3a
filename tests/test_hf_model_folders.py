"""The transformers backends on model folders shaped as users have them: other architectures,
other file layouts, generation settings a checkpoint ships, remote code, hub cache snapshots.

Every model is tiny and randomly initialised, built here with the installed transformers and
an offline tokenizer (:func:`tests.caption_plugin.tiny_tokenizer`); nothing is downloaded.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("transformers")

from pipeline.errors import ConfigError  # noqa: E402
from stages.caption.backends.hf import HFCaptioner  # noqa: E402
from stages.caption.config import HFCaptionConfig  # noqa: E402
from stages.llm_client.hf import folder_fingerprint  # noqa: E402
from stages.triples.backends.hf import HFTripleBackend  # noqa: E402
from stages.triples.config import HFTriplesConfig  # noqa: E402
from tests.caption_plugin import build, jpeg, project, save_tiny_llava, save_tiny_lm, synthetic_scene, tiny_text_config, tiny_tokenizer, tiny_vision_config  # noqa: E402

CAPTIONS = ["a red chair is left of an orange table.", "a lamp is near the door.", "a car"]
IMAGES = [jpeg(synthetic_scene(i, 160, 120)) for i in range(3)]


# ------------------------------------------------------------ builders
def save_lm(path: Path, arch: str, chat_template: bool = True) -> Path:
    """A tiny causal LM of architecture ``arch`` (a transformers model_type) with the tiny tokenizer."""
    import torch
    from transformers import AutoConfig, AutoModelForCausalLM

    tok = tiny_tokenizer()
    if not chat_template:
        tok.chat_template = None  # a base model
    overrides: dict[str, Any] = {"gemma": {"head_dim": 16}}.get(arch, {})
    config = AutoConfig.for_model(arch, **tiny_text_config(tok, **overrides))
    torch.manual_seed(0)
    AutoModelForCausalLM.from_config(config).save_pretrained(path)
    tok.save_pretrained(path)
    return path


IDEFICS_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m.role }}:"
    "{% if m.content is string %}{{ m.content }}{% else %}{% for c in m.content %}"
    "{% if c.type == 'image' %}<image>{% elif c.type == 'text' %}{{ c.text }}{% endif %}{% endfor %}{% endif %}"
    "<|im_end|>\n{% endfor %}{% if add_generation_prompt %}Assistant:{% endif %}"
)


def save_idefics3(path: Path) -> Path:
    """A tiny Idefics3 (the SmolVLM family: SigLIP-style vision tower, pixel shuffle, Llama)."""
    import torch
    from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3ImageProcessor, Idefics3Processor

    tok = tiny_tokenizer()
    tok.add_tokens(["<fake_token_around_image>", "<global-img>", "<end_of_utterance>"], special_tokens=True)
    images = Idefics3ImageProcessor(do_image_splitting=False, size={"longest_edge": 32}, max_image_size={"longest_edge": 32})
    proc = Idefics3Processor(image_processor=images, tokenizer=tok, chat_template=IDEFICS_TEMPLATE, image_seq_len=4)
    config = Idefics3Config(
        text_config=tiny_text_config(tok, model_type="llama"),
        vision_config=tiny_vision_config(initializer_range=0.3),
        scale_factor=2,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
    )
    torch.manual_seed(0)
    Idefics3ForConditionalGeneration(config).save_pretrained(path)
    proc.save_pretrained(path)
    return path


def save_paligemma(path: Path) -> Path:
    """A tiny PaliGemma: a prompt-style VLM whose processor has no chat template."""
    import torch
    from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration, PaliGemmaProcessor, SiglipImageProcessor

    tok = tiny_tokenizer()
    tok.chat_template = None
    proc = PaliGemmaProcessor(image_processor=SiglipImageProcessor(size={"height": 32, "width": 32}), tokenizer=tok)
    config = PaliGemmaConfig(
        text_config=tiny_text_config(tok, model_type="gemma", head_dim=16),
        vision_config=tiny_vision_config(model_type="siglip_vision_model", projection_dim=32),
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        projection_dim=32,
    )
    torch.manual_seed(0)
    PaliGemmaForConditionalGeneration(config).save_pretrained(path)
    proc.save_pretrained(path)
    return path


def save_remote_code_vlm(path: Path, marker: Path) -> Path:
    """A Florence-2-style folder: a model type transformers does not know, whose config.json maps the
    Auto classes to Python files in the folder. Running that code writes ``marker``."""
    save_tiny_llava(path)
    config = json.loads((path / "config.json").read_text())
    config["model_type"] = "acme_vlm"
    config["auto_map"] = {
        "AutoConfig": "configuration_acme.AcmeConfig",
        "AutoModelForImageTextToText": "modeling_acme.AcmeModel",
    }
    (path / "config.json").write_text(json.dumps(config))
    ran = f"open({str(marker)!r}, 'w').write('ran')\n"
    (path / "configuration_acme.py").write_text(
        ran + "from transformers import LlavaConfig\n\nclass AcmeConfig(LlavaConfig):\n    model_type = 'acme_vlm'\n"
    )
    (path / "modeling_acme.py").write_text(
        ran + "from transformers import LlavaForConditionalGeneration\nfrom .configuration_acme import AcmeConfig\n\n"
        "class AcmeModel(LlavaForConditionalGeneration):\n    config_class = AcmeConfig\n"
    )
    return path


def hub_snapshot(src: Path, hub_cache: Path, repo_id: str, commit: str) -> Path:
    """``src`` laid out as huggingface_hub caches a download: snapshots/<commit>/ of links into blobs/."""
    repo = hub_cache / ("models--" + repo_id.replace("/", "--"))
    snap, blobs = repo / "snapshots" / commit, repo / "blobs"
    snap.mkdir(parents=True)
    blobs.mkdir(exist_ok=True)
    for f in sorted(src.iterdir()):
        digest = hashlib.sha256(f.read_bytes()).hexdigest()
        shutil.copyfile(f, blobs / digest)
        os.symlink(os.path.relpath(blobs / digest, snap), snap / f.name)
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(commit)
    return snap


def answers(folder: Path, batch_size: int = 8, **cfg: Any) -> list[str | None]:
    backend = HFTripleBackend(
        HFTriplesConfig(model=str(folder), max_new_tokens=5, device="cpu", batch_size=batch_size, **cfg), 8
    )
    return backend._complete([[{"role": "user", "content": c}] for c in CAPTIONS])


def captions(folder: Path, batch_size: int = 8, **cfg: Any) -> list[str | None]:
    captioner = HFCaptioner(HFCaptionConfig(model=str(folder), max_new_tokens=5, device="cpu", batch_size=batch_size, **cfg))
    return captioner.caption_batch(IMAGES)


def with_generation_config(src: Path, dst: Path, **settings: Any) -> Path:
    shutil.copytree(src, dst)
    gen = json.loads((dst / "generation_config.json").read_text())
    gen.update(settings)
    (dst / "generation_config.json").write_text(json.dumps(gen))
    return dst


@pytest.fixture(scope="module")
def lm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_lm(tmp_path_factory.mktemp("lm") / "lm")


@pytest.fixture(scope="module")
def vlm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_llava(tmp_path_factory.mktemp("vlm") / "vlm")


# ------------------------------------------------- generation settings
@pytest.mark.parametrize(
    "settings",
    [
        {"do_sample": True, "temperature": 0.7, "top_k": 5, "num_return_sequences": 2},  # a sampling checkpoint
        {"return_dict_in_generate": True, "output_scores": True},
        {"output_logits": True, "return_dict_in_generate": True},
        {"stop_strings": ["zzzz"]},
        {"prompt_lookup_num_tokens": 3},
        {"token_healing": True},
        {"max_time": 1e-6},
        {"max_length": 3},
    ],
    ids=lambda s: "+".join(s),
)
def test_a_checkpoints_generation_config_leaves_the_answers_greedy(lm: Path, tmp_path: Path, settings: dict[str, Any]) -> None:
    """generation_config.json is the checkpoint's: it may sample, return several sequences or a dict,
    stop on strings or after a wall-clock time. The answers stay the greedy ones, one per prompt."""
    reference = answers(lm)
    folder = with_generation_config(lm, tmp_path / "lm", **settings)
    got = answers(folder)
    assert got == reference and len(got) == len(CAPTIONS)
    assert answers(folder, batch_size=1) == reference  # and so do batches of one


def test_a_vlm_checkpoints_generation_config_leaves_the_captions_greedy(vlm: Path, tmp_path: Path) -> None:
    reference = captions(vlm)
    folder = with_generation_config(vlm, tmp_path / "vlm", do_sample=True, num_return_sequences=3, return_dict_in_generate=True)
    assert captions(folder) == reference and len(reference) == len(IMAGES)


def test_a_repetition_penalty_of_the_checkpoint_applies_and_keys_the_entries(lm: Path, tmp_path: Path) -> None:
    """Settings that keep decoding greedy are the model's own: they change its answers and its fingerprint."""
    folder = with_generation_config(lm, tmp_path / "lm", repetition_penalty=3.0, no_repeat_ngram_size=1)
    assert answers(folder) == answers(folder)
    assert answers(folder) != answers(lm)
    assert folder_fingerprint(str(folder)) != folder_fingerprint(str(lm))


# ----------------------------------------------------------- file layouts
def test_llm_folder_layouts_load_the_same_model(lm: Path, tmp_path: Path) -> None:
    import torch
    from transformers import AutoModelForCausalLM

    reference = answers(lm)
    sharded = shutil.copytree(lm, tmp_path / "sharded")
    (sharded / "model.safetensors").unlink()
    AutoModelForCausalLM.from_pretrained(lm).save_pretrained(sharded, max_shard_size="50KB")
    assert (sharded / "model.safetensors.index.json").is_file() and len(list(sharded.glob("model-*.safetensors"))) > 1
    assert answers(sharded) == reference

    legacy = shutil.copytree(lm, tmp_path / "legacy")  # only pytorch_model.bin, as older checkpoints ship
    (legacy / "model.safetensors").unlink()
    torch.save(AutoModelForCausalLM.from_pretrained(lm).state_dict(), legacy / "pytorch_model.bin")
    assert answers(legacy) == reference
    assert folder_fingerprint(str(legacy)) != folder_fingerprint(str(lm))

    in_config = shutil.copytree(lm, tmp_path / "template-in-tokenizer-config")  # how transformers < 4.43 saved it
    template = (in_config / "chat_template.jinja").read_text()
    (in_config / "chat_template.jinja").unlink()
    tok_cfg = json.loads((in_config / "tokenizer_config.json").read_text())
    (in_config / "tokenizer_config.json").write_text(json.dumps({**tok_cfg, "chat_template": template}))
    assert answers(in_config) == reference


def test_vlm_folder_layouts_load_the_same_model(vlm: Path, tmp_path: Path) -> None:
    import torch
    from transformers import AutoModelForImageTextToText

    reference_captions = captions(vlm)
    json_template = shutil.copytree(vlm, tmp_path / "chat-template-json")  # a processor's chat_template.json
    template = (json_template / "chat_template.jinja").read_text()
    (json_template / "chat_template.jinja").unlink()
    (json_template / "chat_template.json").write_text(json.dumps({"chat_template": template}))
    assert captions(json_template) == reference_captions
    vlm_legacy = shutil.copytree(vlm, tmp_path / "vlm-legacy")
    (vlm_legacy / "model.safetensors").unlink()
    torch.save(AutoModelForImageTextToText.from_pretrained(vlm).state_dict(), vlm_legacy / "pytorch_model.bin")
    assert captions(vlm_legacy) == reference_captions


def test_a_hub_cache_snapshot_is_the_same_model_as_its_folder(lm: Path, tmp_path: Path) -> None:
    snap = hub_snapshot(lm, tmp_path / "hub", "acme/tiny-lm", "a" * 40)
    assert all(p.is_symlink() for p in snap.iterdir())
    assert answers(snap) == answers(lm)
    assert folder_fingerprint(str(snap)) == folder_fingerprint(str(lm))  # keyed by contents, not by links or path


def test_bfloat16_weights_run_on_cpu_deterministically(lm: Path, vlm: Path, tmp_path: Path) -> None:
    import torch
    from transformers import AutoModelForCausalLM

    bf16 = shutil.copytree(lm, tmp_path / "bf16")
    AutoModelForCausalLM.from_pretrained(lm, dtype=torch.bfloat16).save_pretrained(bf16)
    got = answers(bf16, dtype="bfloat16")
    assert got == answers(bf16, dtype="bfloat16") and all(isinstance(a, str) for a in got)
    assert captions(vlm, dtype="bfloat16") == captions(vlm, dtype="bfloat16")
    # and bfloat16 is what ran, as the entry's description says
    backend = HFTripleBackend(HFTriplesConfig(model=str(bf16), max_new_tokens=5, device="cpu", dtype="bfloat16"), 8)
    captioner = HFCaptioner(HFCaptionConfig(model=str(vlm), max_new_tokens=5, device="cpu", dtype="bfloat16"))
    for loaded, info in ((backend.loaded, backend.describe_info()), (captioner.loaded, captioner.describe_info())):
        assert info["dtype"] == "bfloat16" and {p.dtype for p in loaded.model.parameters()} == {torch.bfloat16}


# ------------------------------------------------------------- architectures
@pytest.mark.parametrize("arch", ["llama", "phi3", "gemma", "mistral"])
def test_llm_architectures_answer_batch_invariantly(arch: str, tmp_path: Path) -> None:
    folder = save_lm(tmp_path / arch, arch)
    backend = HFTripleBackend(HFTriplesConfig(model=str(folder), max_new_tokens=5, device="cpu", batch_size=2), 8)
    got = backend._complete([[{"role": "user", "content": c}] for c in CAPTIONS])
    assert got == answers(folder, batch_size=1)
    assert len(set(got)) > 1  # the prompt reaches the model
    info = backend.describe_info()
    assert info["model_type"] == arch and info["chat_template"] is True


def test_a_base_llm_without_chat_template_is_prompted_with_plain_text(tmp_path: Path) -> None:
    folder = save_lm(tmp_path / "base", "qwen2", chat_template=False)
    backend = HFTripleBackend(HFTriplesConfig(model=str(folder), max_new_tokens=5, device="cpu"), 8)
    assert backend.describe_info()["chat_template"] is False
    prompted: list[str] = []

    class Spy:  # the tokenizer, recording the texts it is called on
        def __init__(self, tok: Any) -> None:
            self.tok = tok

        def __call__(self, texts: list[str], **kw: Any) -> Any:
            prompted.extend(texts)
            return self.tok(texts, **kw)

        def __getattr__(self, name: str) -> Any:
            return getattr(self.tok, name)

    backend.loaded.tokenizer = Spy(backend.loaded.tokenizer)
    results = backend.triples_batch(CAPTIONS)
    assert len(results) == len(CAPTIONS) and backend.generate_calls >= 1
    # each prompt is the extraction prompt's turns as plain text, the caption in it, no chat markup
    assert len(prompted) >= len(CAPTIONS)
    for caption in CAPTIONS:
        text = next(t for t in prompted if caption in t)
        assert text.endswith("\n\n") and "<|im_start|>" not in text and "<|" not in text


def test_idefics3_captions_are_the_models_and_batch_invariant(tmp_path: Path) -> None:
    folder = save_idefics3(tmp_path / "idefics3")
    captioner = HFCaptioner(HFCaptionConfig(model=str(folder), max_new_tokens=5, device="cpu", batch_size=2))
    got = captioner.caption_batch(IMAGES)
    assert got == captions(folder, batch_size=1) and all(isinstance(c, str) and c for c in got)
    assert captioner.describe_info()["model_type"] == "idefics3"


def test_models_that_cannot_caption_are_config_errors_naming_the_folder(vlm: Path, tmp_path: Path) -> None:
    pali = save_paligemma(tmp_path / "paligemma")  # a prompt-style VLM, no chat template
    with pytest.raises(ConfigError, match=r"stages\.caption\.transformers\.model: '.*paligemma' has no chat template"):
        HFCaptioner(HFCaptionConfig(model=str(pali), device="cpu"))
    no_processor = shutil.copytree(vlm, tmp_path / "no-processor")  # only the tokenizer was saved
    (no_processor / "processor_config.json").unlink()
    with pytest.raises(ConfigError, match=r"stages\.caption\.transformers\.model: .*no-processor.*preprocessor_config\.json"):
        HFCaptioner(HFCaptionConfig(model=str(no_processor), device="cpu"))
    # each backend given the other's model: the error says where it fits
    with pytest.raises(
        ConfigError,
        match=r"stages\.triples\.transformers\.model: .*paligemma' is a 'paligemma' model.*"
        r"it is a vision-language model: it can caption frames, stages\.caption\.transformers\.model",
    ):
        HFTripleBackend(HFTriplesConfig(model=str(pali), device="cpu"), 8)
    llm = save_lm(tmp_path / "llama", "llama")
    with pytest.raises(
        ConfigError,
        match=r"stages\.caption\.transformers\.model: .*llama' is a 'llama' model.*"
        r"it is a text-only language model: it can extract triples, stages\.triples\.transformers\.model",
    ):
        HFCaptioner(HFCaptionConfig(model=str(llm), device="cpu"))


def test_a_qwen2_vl_processor_without_torchvision_is_a_one_line_config_error(tmp_path: Path) -> None:
    """Qwen2/2.5-VL processors need torchvision (the ml extra does not install it): the error names the fix."""
    try:
        import torchvision  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("torchvision is installed")
    from transformers import Qwen2VLImageProcessor

    folder = save_tiny_llava(tmp_path / "qwen-vl")  # weights of any VLM: loading stops at the processor
    config = json.loads((folder / "config.json").read_text())
    (folder / "processor_config.json").unlink()
    Qwen2VLImageProcessor().save_pretrained(folder)
    pre = json.loads((folder / "preprocessor_config.json").read_text())
    (folder / "preprocessor_config.json").write_text(json.dumps({**pre, "processor_class": "Qwen2_5_VLProcessor"}))
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(ConfigError, match=r"needs a package that is not installed.*torchvision") as err:
        HFCaptioner(HFCaptionConfig(model=str(folder), device="cpu"))
    assert "\n" not in str(err.value)


# ----------------------------------------------- weights that do not fit
def test_weights_missing_for_the_architecture_are_a_config_error(lm: Path, tmp_path: Path) -> None:
    """transformers fills parameters without weights with fresh random values (a warning table only):
    answers would be noise, different on every load, yet keyed as this folder's."""
    from safetensors.torch import load_file, save_file

    partial = shutil.copytree(lm, tmp_path / "partial")
    weights = load_file(partial / "model.safetensors")
    dropped = sorted(k for k in weights if ".layers.1." in k)
    save_file({k: v for k, v in weights.items() if k not in dropped}, partial / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(ConfigError, match=rf"stages\.triples\.transformers\.model: '.*partial' has no weights for {len(dropped)} of"):
        HFTripleBackend(HFTriplesConfig(model=str(partial), device="cpu"), 8)
    extra = shutil.copytree(lm, tmp_path / "extra")  # weights the model does not use are harmless
    save_file({**weights, "mtp.head.weight": weights["lm_head.weight"].clone()}, extra / "model.safetensors", metadata={"format": "pt"})
    assert answers(extra) == answers(lm)


def test_a_prompt_longer_than_a_learned_position_table_is_a_config_error(tmp_path: Path) -> None:
    """GPT-2-style models index a table of positions: past it torch raises IndexError deep inside the model."""
    import torch
    from transformers import GPT2Config, GPT2LMHeadModel

    tok = tiny_tokenizer()
    positions = 64
    config = GPT2Config(
        vocab_size=len(tok), n_positions=positions, n_embd=32, n_layer=1, n_head=2,
        eos_token_id=tok.convert_tokens_to_ids("<|im_end|>"), pad_token_id=tok.convert_tokens_to_ids("<|endoftext|>"),
    )  # fmt: skip
    torch.manual_seed(0)
    GPT2LMHeadModel(config).save_pretrained(tmp_path / "gpt2")
    tok.save_pretrained(tmp_path / "gpt2")
    backend = HFTripleBackend(HFTriplesConfig(model=str(tmp_path / "gpt2"), max_new_tokens=5, device="cpu"), 8)
    prompt_len = len(tok(backend._text(backend.extractor._first(CAPTIONS[0])))["input_ids"])
    assert prompt_len > positions  # the default prompt does not fit
    with pytest.raises(
        ConfigError,
        match=rf"stages\.triples\.transformers\.model: '.*gpt2' has a context of {positions} tokens, but the prompt takes "
        rf"{prompt_len} and stages\.triples\.transformers\.max_new_tokens = 5 more",
    ):
        backend.triples_batch(CAPTIONS[:1])


# -------------------------------------------------------------- remote code
def test_remote_code_is_refused_with_the_setting_to_allow_it_and_never_run(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    folder = save_remote_code_vlm(tmp_path / "florence-like", marker)
    with pytest.raises(ConfigError) as err:
        HFCaptioner(HFCaptionConfig(model=str(folder), device="cpu"))
    msg = str(err.value)
    assert msg.startswith(f"stages.caption.transformers.model: '{folder}' needs its own Python model code")
    assert "configuration_acme.py, modeling_acme.py" in msg and "stages.caption.transformers.trust_remote_code = true" in msg
    assert "\n" not in msg and not marker.exists()


def test_remote_code_runs_when_allowed_and_is_keyed_by_its_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import transformers.dynamic_module_utils as dyn

    monkeypatch.setattr(dyn, "HF_MODULES_CACHE", str(tmp_path / "modules"))  # not the user's cache
    marker = tmp_path / "ran"
    folder = save_remote_code_vlm(tmp_path / "florence-like", marker)
    before = folder_fingerprint(str(folder))
    code = folder / "modeling_acme.py"
    code.write_text(code.read_text() + "# edited\n")
    assert folder_fingerprint(str(folder)) != before  # the code is part of what the entries are keyed by
    # the subclass loads the checkpoint under other parameter names: refused, not run with a random head
    with pytest.raises(ConfigError, match=r"has no weights for \d+ of the model's parameters"):
        HFCaptioner(HFCaptionConfig(model=str(folder), device="cpu", trust_remote_code=True))
    assert marker.exists()


def test_a_known_model_type_with_unrun_remote_code_names_the_setting(tmp_path: Path) -> None:
    """A folder with auto_map whose model_type transformers also knows (Florence-2 since transformers 4.56)
    loads transformers' class, not the folder's code; weights it lacks point at trust_remote_code."""
    from safetensors.torch import load_file, save_file

    folder = save_tiny_llava(tmp_path / "own-code")
    config = json.loads((folder / "config.json").read_text())
    config["auto_map"] = {"AutoModelForImageTextToText": "modeling_own.OwnModel"}
    (folder / "config.json").write_text(json.dumps(config))
    weights = load_file(folder / "model.safetensors")
    head = [k for k in weights if k.endswith("lm_head.weight")]
    save_file({k: v for k, v in weights.items() if k not in head}, folder / "model.safetensors", metadata={"format": "pt"})
    with pytest.raises(
        ConfigError, match=r"has no weights for 1 of .*which was not run: set stages\.caption\.transformers\.trust_remote_code = true"
    ):
        HFCaptioner(HFCaptionConfig(model=str(folder), device="cpu"))


# ------------------------------------------------------------ through the stage
def test_the_stage_keys_a_folder_by_its_contents(tmp_path: Path) -> None:
    folder = save_idefics3(tmp_path / "models" / "idefics3")
    images = IMAGES[:2]

    def toml(model: Path) -> str:
        return (
            f'\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "{model}"\n'
            'max_new_tokens = 5\ndevice = "cpu"\n'
        )

    first = build(project(tmp_path / "p", images, toml(folder)), "caption")["caption"]
    assert [r["caption"] for r in first.rows] == HFCaptioner(
        HFCaptionConfig(model=str(folder), max_new_tokens=5, device="cpu")
    ).caption_batch(images)
    moved = shutil.copytree(folder, tmp_path / "elsewhere" / "vlm")
    again = build(project(tmp_path / "p", images, toml(moved)), "caption")["caption"]
    assert again.status == "HIT" and again.key == first.key
    with_generation_config(moved, tmp_path / "edited", repetition_penalty=2.0)
    edited = build(project(tmp_path / "p", images, toml(tmp_path / "edited")), "caption")["caption"]
    assert edited.key != first.key and edited.status == "MISS"


@pytest.mark.slow
def test_a_cached_hub_id_loads_offline_and_an_uncached_one_is_one_error(tmp_path: Path) -> None:
    from tests.conftest import run_cli

    hub_snapshot(save_tiny_lm(tmp_path / "tuple-lm", first_tokens=["(chair,Ġon,Ġtable)"], constant=True), tmp_path / "hub", "acme/tiny-lm", "c" * 40)
    toml = '\n[stages.triples]\nbackend = "transformers"\n[stages.triples.transformers]\nmodel = "acme/tiny-lm"\nmax_new_tokens = 3\ndevice = "cpu"\n'
    root = project(tmp_path / "p", IMAGES[:2], toml)
    env = {"HF_HUB_OFFLINE": "1", "HF_HUB_CACHE": str(tmp_path / "hub")}
    ok = run_cli(["run", "triples"], root, **env)
    assert ok.returncode == 0, ok.stderr
    built = build(root, "triples")["triples"]  # the entry the CLI built, read back
    assert built.status == "HIT"
    assert built.rows and all(r["triples"] == [{"subject": "chair", "predicate": "on", "object": "table"}] for r in built.rows)
    assert built.manifest["report"]["info"]["resolved_revision"] == "c" * 40  # which snapshot made it
    assert built.manifest["report"]["counters"]["unpinned_hub_model"] == 1  # ... and that another could follow it
    assert any(f'pin stages.triples.transformers.revision = "{"c" * 40}"' in w for w in built.manifest["report"]["warnings"])
    bad = run_cli(["run", "triples", "--set", "triples.transformers.model=acme/not-cached"], root, **env)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    last = bad.stderr.strip().splitlines()[-1]
    assert last.startswith("error: stages.triples.transformers.model: cannot load 'acme/not-cached'")
    # a mistyped relative folder reads as a hub id (org/name): the message covers that reading too
    assert "if 'acme/not-cached' was meant as a local folder: there is none" in last


@pytest.mark.parametrize("stage_name", ["caption", "triples"])
def test_a_hub_id_not_pinned_to_a_commit_is_a_counted_warning(lm: Path, stage_name: str) -> None:
    from types import SimpleNamespace

    from pipeline.stage import StageReport
    from stages import default_registry

    stage = default_registry().stage(stage_name)

    def warned(**settings: Any) -> StageReport:
        config = stage.config_model.model_validate({"backend": "transformers", "transformers": settings})
        report = StageReport(info={"resolved_revision": "c" * 40})
        stage._unpinned_hub_model(SimpleNamespace(config=config, report=report))
        return report

    moving = warned(model="acme/tiny", revision="main")
    assert moving.counters == {"unpinned_hub_model": 1}
    (warning,) = moving.warnings
    assert f"stages.{stage_name}.transformers.model 'acme/tiny' is a hub id at revision 'main', not a commit" in warning
    assert f'pin stages.{stage_name}.transformers.revision = "{"c" * 40}"' in warning
    assert warned(model="acme/tiny").counters == {"unpinned_hub_model": 1}  # no revision: main
    pinned = warned(model="acme/tiny", revision="0123456789abcdef0123456789abcdef01234567")
    assert not pinned.counters and not pinned.warnings
    folder = warned(model=str(lm))  # a local folder is keyed by its files
    assert not folder.counters and not folder.warnings


def test_loading_a_model_draws_no_progress_bar_into_the_stages_output(lm: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from transformers.utils import logging as transformers_logging

    transformers_logging.enable_progress_bar()  # as a fresh process starts
    capfd.readouterr()
    assert answers(lm)
    err = capfd.readouterr().err
    assert "Loading" not in err and "it/s" not in err, err
