"""Loading Hugging Face models for the ``transformers`` backends, and greedy
batched generation.

A model is named by a hub id (``Qwen/Qwen2.5-VL-3B-Instruct``, optionally
pinned with ``revision``) or a local folder written by ``save_pretrained``;
both go through the same ``from_pretrained`` calls. Every way loading can
fail that a user can fix (a missing folder, no network for a hub id, a model
of the wrong kind, a processor that needs a missing package) becomes one
:class:`~pipeline.errors.ConfigError` naming the config field and the fix.

torch and transformers are imported inside the functions.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from pipeline.errors import ConfigError
from pipeline.plan_reads import saw_file, saw_listing
from pipeline.stage import StageConfig, unkeyed
from stages.llm_client.answer_length import too_long

Kind = Literal["image-text-to-text", "causal-lm"]
DType = Literal["auto", "float32", "bfloat16", "float16"]


class HFModelConfig(StageConfig):
    """How to load and run one transformers model (shared by caption and triples)."""

    model: str = Field(description="Hub id (org/name) or a local folder saved with save_pretrained.")
    revision: str | None = Field(
        None, description="Hub branch, tag or commit; pin a commit for reproducible entries. Ignored for folders."
    )
    dtype: DType = Field(
        "auto", description="Weights/compute dtype; auto = bfloat16 on CUDA (float16 without bf16), float32 on CPU."
    )
    device: str = unkeyed("auto", description="auto, cpu, cuda, cuda:N or mps (with dtype auto it picks the dtype).")
    batch_size: int = unkeyed(8, ge=1, le=4096, description="Prompts per generate() call.")
    max_new_tokens: int = Field(128, ge=1, le=32768)
    trust_remote_code: bool = Field(False, description="Allow model code from the hub repo (only for repos you trust).")


@dataclass
class LoadedModel:
    model: Any
    #: the processor (image-text-to-text) or the tokenizer (causal LM)
    processor: Any
    tokenizer: Any
    device: str
    dtype: Any
    info: dict[str, Any] = field(default_factory=dict)
    #: why the last refused answer was refused ("" while none was)
    last_error: str = ""
    #: answers refused as longer than max_new_tokens can give
    refused: int = 0


def _transformers_kwargs_dtype(dtype: Any) -> dict[str, Any]:
    import transformers

    major, minor = (int(x) for x in transformers.__version__.split(".")[:2])
    return {"dtype": dtype} if (major, minor) >= (4, 56) else {"torch_dtype": dtype}


def resolve_device(spec: str, where: str) -> str:
    import torch

    s = spec.strip().lower()
    if s == "auto":
        if torch.cuda.is_available():
            return "cuda"
        mps = getattr(torch.backends, "mps", None)
        if mps is not None and mps.is_available():
            return "mps"
        return "cpu"
    if s.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"{where}.device: '{spec}' asked for, but torch sees no CUDA GPU; use 'cpu' or 'auto'")
        return s
    if s == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ConfigError(f"{where}.device: 'mps' asked for, but this torch has no MPS device; use 'cpu' or 'auto'")
        return s
    if s == "cpu":
        return s
    raise ConfigError(f"{where}.device: unknown device '{spec}'; use auto, cpu, cuda, cuda:N or mps")


def resolve_dtype(spec: DType, device: str) -> Any:
    import torch

    if spec == "auto":
        if device.startswith("cuda"):
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        if device == "mps":
            return torch.float16
        return torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[spec]


def model_source(model: str, where: str, example: str) -> tuple[str, bool]:
    """(what to pass to from_pretrained, is it a local folder)."""
    path = Path(model).expanduser()
    if path.exists():
        if not path.is_dir() or not (path / "config.json").is_file():
            raise ConfigError(
                f"{where}.model: '{model}' is not a model folder (no config.json in it); point it at a folder "
                f"written by save_pretrained or use a hub id such as {example}"
            )
        return str(path), True
    looks_local = model.startswith(("/", "./", "../", "~", ".\\")) or model.count("/") > 1 or "\\" in model
    if looks_local:
        raise ConfigError(
            f"{where}.model: local model folder '{model}' does not exist; fix the path or use a hub id such as {example}"
        )
    return model, False


def local_model_extras(model: str) -> dict[str, str]:
    """Key material for a model named by a local folder: its fingerprint, so
    replacing the weights in place rebuilds the entries made with them. Hub
    ids need none: their revision is in the config."""
    path = Path(model).expanduser()
    saw_file(path / "config.json")  # a folder that appears (or goes) where a hub id was read changes the key
    if is_model_folder(model):
        return {"model_fingerprint": folder_fingerprint(str(path))}
    return {}


def is_model_folder(model: str) -> bool:
    """``model`` names a local folder written by save_pretrained (else a hub id, or a path that is missing)."""
    path = Path(model).expanduser()
    return path.is_dir() and (path / "config.json").is_file()


# the files of a model folder that decide what it generates: config and generation settings, weights,
# tokenizer (vocab, merges, sentencepiece, tiktoken), chat template, remote code. A README or
# .gitattributes beside them changes nothing.
_MODEL_FILE_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".json", ".model", ".jinja", ".txt", ".py", ".tiktoken")


def folder_fingerprint(path: str) -> str:
    """sha256 over the names and contents of a model folder's files.

    Contents, not sizes: weights fine-tuned from the same model and saved over the
    same folder keep every size. Each file is read once per version of it (the
    :class:`pipeline.filehash.FileDigests` memo, as for recordings), so only the
    first plan after new weights pays for hashing them.
    """
    root = Path(path)
    saw_listing(root)
    files = [p for p in sorted(root.iterdir()) if p.suffix in _MODEL_FILE_SUFFIXES and p.is_file()]
    for p in files:
        saw_file(p)  # the rerun record sees every file, also when the fingerprint comes from _contents_digest's cache
    # every plan asks once per recording and stage: by the files' identities, the digest memo is opened once
    idents = tuple((p.name, *_identity(p.stat())) for p in files)
    return _contents_digest(str(root), idents)


def _identity(st: os.stat_result) -> tuple[int, int, int, int, int]:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


@functools.lru_cache(maxsize=32)
def _contents_digest(root: str, idents: tuple[tuple[Any, ...], ...]) -> str:
    """The fingerprint of the files ``idents`` names (name, then FileDigests' identity of the file)."""
    from pipeline.filehash import FileDigests

    h = hashlib.sha256()
    digests = FileDigests()
    try:
        for name, *_ in idents:
            digest, _ = digests.digest(Path(root) / name)
            h.update(f"{name}:{digest}\n".encode())
    finally:
        digests.close()
    return h.hexdigest()[:16]


def _hub_error(where: str, model: str, revision: str | None, exc: BaseException) -> ConfigError:
    reason = " ".join(str(exc).split())
    if len(reason) > 200:
        reason = reason[:200] + "..."
    rev = f" at revision '{revision}'" if revision else ""
    offline = " (this machine may be offline)" if os.environ.get("HF_HUB_OFFLINE") != "1" else ""
    return ConfigError(
        f"{where}.model: cannot load '{model}'{rev} from the Hugging Face hub{offline}: {reason}. "
        f"Download it on a machine with network (`hf download {model}`), copy the folder here and set "
        f"{where}.model to its path (if '{model}' was meant as a local folder: there is none, relative paths are "
        "read from the project's folder)"
    )


def _check_kind(config: Any, kind: Kind, where: str, model: str, example: str) -> None:
    """Reject a model whose architecture transformers cannot load as ``kind``."""
    try:
        from transformers.models.auto import modeling_auto
    except ImportError:  # pragma: no cover - very old transformers: loading reports it
        return
    names = (
        modeling_auto.MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES
        if kind == "image-text-to-text"
        else modeling_auto.MODEL_FOR_CAUSAL_LM_MAPPING_NAMES
    )
    other = (
        modeling_auto.MODEL_FOR_CAUSAL_LM_MAPPING_NAMES
        if kind == "image-text-to-text"
        else modeling_auto.MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES
    )
    model_type = getattr(config, "model_type", None)
    if model_type is not None and model_type not in names and not getattr(config, "auto_map", None):
        what = "an image-text-to-text (vision-language)" if kind == "image-text-to-text" else "a causal language"
        # a model given to the other backend: say where it does fit
        belongs = ""
        if model_type in other:
            belongs = (
                " (it is a text-only language model: it can extract triples, stages.triples.transformers.model)"
                if kind == "image-text-to-text"
                else " (it is a vision-language model: it can caption frames, stages.caption.transformers.model)"
            )
        raise ConfigError(
            f"{where}.model: '{model}' is a '{model_type}' model, which transformers cannot load as {what} "
            f"model{belongs}; choose one that is, e.g. {example}"
        )


def _one_line(exc: BaseException, limit: int = 400) -> str:
    """An exception's message on one line (transformers' span several), cut to ``limit`` characters."""
    reason = " ".join(str(exc).split())
    return reason if len(reason) <= limit else reason[:limit] + "..."


def _cached_commit(repo_id: str, revision: str | None) -> str | None:
    """The commit of the hub cache snapshot a hub id was loaded from (transformers leaves the config's
    commit unset when it loads offline): the manifest then still says which weights made the entry."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - transformers depends on it
        return None
    try:
        found = try_to_load_from_cache(repo_id, "config.json", revision=revision)
    except Exception:  # an id huggingface_hub refuses: nothing to report, loading already succeeded
        return None
    if not isinstance(found, str):
        return None
    snapshot = Path(found).parent
    return snapshot.name if snapshot.parent.name == "snapshots" else None


def _remote_code_error(where: str, model: str, src: str, local: bool) -> ConfigError:
    code = sorted(p.name for p in Path(src).glob("*.py")) if local else []
    shipped = f" ({', '.join(code)})" if code else ""
    return ConfigError(
        f"{where}.model: '{model}' needs its own Python model code{shipped}, which is not run unless you allow it; "
        f"read that code, then set {where}.trust_remote_code = true if you trust it, or choose a model that "
        "transformers supports natively"
    )


def _check_weights(loading: dict[str, Any], where: str, model: str, unrun_code: bool) -> None:
    """Refuse a checkpoint whose weights do not cover the architecture its config names.

    transformers fills the parameters it finds no weights for with fresh random values and only
    prints a table: the answers would be noise, and different noise on every load, while the
    entries they go into are keyed as this model's."""
    missing = sorted(loading.get("missing_keys") or ())
    mismatched = sorted(str(m[0]) if isinstance(m, tuple) else str(m) for m in loading.get("mismatched_keys") or ())
    if not missing and not mismatched:
        return
    bad = missing or mismatched
    what = "has no weights for" if missing else "has weights of the wrong shape for"
    fix = "download or save the model again (save_pretrained writes config and weights together)"
    if unrun_code:
        # transformers' own class of that name was used instead of the folder's code, whose weights it lacks
        fix = (
            "the folder ships its own model code (auto_map in config.json), which was not run: set "
            f"{where}.trust_remote_code = true if you trust that code, or {fix}"
        )
    raise ConfigError(
        f"{where}.model: '{model}' {what} {len(bad)} of the model's parameters (e.g. {', '.join(bad[:3])}), so "
        f"they would be random: the weights are incomplete or belong to another architecture than config.json names; {fix}"
    )


def load_model(cfg: HFModelConfig, kind: Kind, where: str, example: str) -> LoadedModel:
    """Load processor/tokenizer and model for ``kind``, on the configured device and dtype."""
    try:
        import torch  # noqa: F401
        import transformers
    except ImportError as exc:
        raise ConfigError(
            f"{where}: the transformers backend needs torch and transformers ({exc}); "
            "install the ml extra: pip install -e '.[ml]'"
        ) from None
    from transformers import AutoConfig
    from transformers.utils import logging as transformers_logging

    # its "Loading weights" bars would break into the stage's own progress line; a hub download's
    # bars are huggingface_hub's and stay
    transformers_logging.disable_progress_bar()
    src, local = model_source(cfg.model, where, example)
    rev = None if local else cfg.revision
    common: dict[str, Any] = {"revision": rev, "trust_remote_code": cfg.trust_remote_code}
    try:
        config = AutoConfig.from_pretrained(src, **common)
    except OSError as exc:
        if local:
            raise ConfigError(f"{where}.model: cannot read the model config in '{src}': {exc}") from None
        raise _hub_error(where, cfg.model, rev, exc) from None
    except ValueError as exc:
        if "trust_remote_code" in str(exc):
            raise _remote_code_error(where, cfg.model, src, local) from None
        raise ConfigError(f"{where}.model: transformers does not know the model in '{cfg.model}': {_one_line(exc)}") from None
    _check_kind(config, kind, where, cfg.model, example)

    device = resolve_device(cfg.device, where)
    dtype = resolve_dtype(cfg.dtype, device)
    try:
        if kind == "image-text-to-text":
            from transformers import AutoModelForImageTextToText, AutoProcessor

            processor = AutoProcessor.from_pretrained(src, **common)
            tokenizer = getattr(processor, "tokenizer", None)
            if tokenizer is None or getattr(processor, "image_processor", None) is None:
                raise ConfigError(
                    f"{where}.model: '{cfg.model}' ships no image processor, so it cannot read images; "
                    f"choose a vision-language model such as {example}"
                )
            model, loading = AutoModelForImageTextToText.from_pretrained(
                src, **common, **_transformers_kwargs_dtype(dtype), output_loading_info=True
            )
        else:
            from transformers import AutoModelForCausalLM, AutoTokenizer

            processor = tokenizer = AutoTokenizer.from_pretrained(src, **common)
            model, loading = AutoModelForCausalLM.from_pretrained(
                src, **common, **_transformers_kwargs_dtype(dtype), output_loading_info=True
            )
    except ConfigError:
        raise
    except OSError as exc:
        if local:
            raise ConfigError(f"{where}.model: cannot load the model files in '{src}': {exc}") from None
        raise _hub_error(where, cfg.model, rev, exc) from None
    except ImportError as exc:
        raise ConfigError(
            f"{where}.model: loading '{cfg.model}' needs a package that is not installed ({_one_line(exc)}); install it "
            "(Qwen2-VL-family processors need torchvision) and rerun"
        ) from None
    except ValueError as exc:
        if "trust_remote_code" in str(exc):
            raise _remote_code_error(where, cfg.model, src, local) from None
        raise ConfigError(f"{where}.model: transformers cannot load '{cfg.model}' as {kind}: {_one_line(exc)}") from None
    except Exception as exc:
        # a truncated or overwritten weights file: safetensors' own error type derives from Exception alone
        if type(exc).__name__ != "SafetensorError":
            raise
        raise ConfigError(
            f"{where}.model: the weights in '{src}' cannot be read ({exc}); the file is damaged or incomplete: "
            "download or save the model again"
        ) from None
    _check_weights(loading, where, cfg.model, bool(getattr(config, "auto_map", None)) and not cfg.trust_remote_code)
    if not tokenizer("a chair", add_special_tokens=False)["input_ids"]:
        # transformers builds an empty tokenizer from the config alone when the folder has no tokenizer
        # files; every prompt would then be zero tokens and generate() fail deep inside the model
        raise ConfigError(
            f"{where}.model: '{cfg.model}' has no usable tokenizer (it turns text into no tokens); the folder "
            "lacks tokenizer.json / tokenizer_config.json: save the tokenizer (or processor) into it with save_pretrained"
        )

    tokenizer.padding_side = "left"  # decoder-only batched generation pads on the left
    if tokenizer.pad_token_id is None:
        tokenizer.pad_token = tokenizer.eos_token
    model.to(device)
    model.eval()
    info: dict[str, Any] = {
        "model": cfg.model,
        "revision": cfg.revision if not local else None,
        "model_type": getattr(config, "model_type", None),
        "dtype": str(dtype).replace("torch.", ""),
        "device": device,
        "transformers": transformers.__version__,
    }
    commit = getattr(config, "_commit_hash", None) or (None if local else _cached_commit(cfg.model, rev))
    if commit and not local:
        info["resolved_revision"] = commit
    if local:
        info["local_fingerprint"] = folder_fingerprint(src)
    return LoadedModel(model=model, processor=processor, tokenizer=tokenizer, device=device, dtype=dtype, info=info)


#: generation_config.json settings that would make generate() other than one greedy answer per prompt,
#: and what greedy decoding needs instead. Settings that keep it greedy (eos ids, repetition penalty,
#: suppressed tokens) stay: they are the checkpoint's and are keyed by its files.
_GREEDY_OVERRIDES: dict[str, Any] = {
    # sampling parameters: ignored by greedy decoding, they only draw warnings
    **dict.fromkeys(("temperature", "top_p", "top_k", "min_p", "typical_p", "top_h", "epsilon_cutoff", "eta_cutoff")),
    # more rows than prompts: the answers would no longer line up with their prompts
    "num_return_sequences": 1,
    # a GenerateOutput instead of the token tensor the answers are cut from
    "return_dict_in_generate": False,
    "output_scores": False,
    "output_logits": False,
    "output_attentions": False,
    "output_hidden_states": False,
    # a wall-clock limit: where it stops would vary from run to run, and the cache assumes it does not
    "max_time": None,
    # other decoding strategies (contrastive search, DoLa, group beam search, constraints)
    "penalty_alpha": None,
    "dola_layers": None,
    "num_beam_groups": None,
    "diversity_penalty": None,
    "constraints": None,
    "force_words_ids": None,
    # rewrites the prompt's last tokens: the answer could no longer be cut off after the prompt
    "token_healing": False,
    # speculative decoding from the prompt or early layers: one prompt per call only
    "prompt_lookup_num_tokens": None,
    "assistant_early_exit": None,
}


def generate_greedy(loaded: LoadedModel, inputs: Any, max_new_tokens: int, where: str) -> list[str | None]:
    """Greedy-decode a padded batch; returns only the new text of each row, None for a row whose
    text is longer than ``max_new_tokens`` can give (a failed answer, see :mod:`answer_length`)."""
    import torch

    inputs = inputs.to(loaded.device)
    if loaded.dtype != torch.float32:  # pixel values follow the weights' dtype
        for k, v in list(inputs.items()):
            if torch.is_tensor(v) and v.is_floating_point():
                inputs[k] = v.to(loaded.dtype)
    tok = loaded.tokenizer
    gen_cfg = loaded.model.generation_config
    kwargs: dict[str, Any] = {"max_new_tokens": max_new_tokens, "do_sample": False, "num_beams": 1}
    for name, greedy in _GREEDY_OVERRIDES.items():
        value = getattr(gen_cfg, name, None)
        if value is not None and value != greedy:  # only what the checkpoint sets: older versions lack some
            kwargs[name] = greedy
    if gen_cfg.pad_token_id is None:
        kwargs["pad_token_id"] = tok.pad_token_id
    if getattr(gen_cfg, "stop_strings", None):
        kwargs["tokenizer"] = tok  # generate() needs it to find a checkpoint's stop strings in the text
    try:
        with torch.inference_mode():
            out = loaded.model.generate(**inputs, **kwargs)
    except torch.OutOfMemoryError:
        raise ConfigError(
            f"{where}.batch_size: {loaded.device} ran out of memory generating a batch of {len(inputs['input_ids'])}; "
            "lower batch_size (or max_new_tokens, or use a smaller dtype)"
        ) from None
    except IndexError:
        # a model with learned absolute positions (GPT-2, OPT, BLOOM-style) indexes past its table when
        # prompt and answer are longer than its context; rotary models only degrade there
        prompt_len = int(inputs["input_ids"].shape[1])
        limit = _context_length(loaded.model.config)
        if limit is None or prompt_len + max_new_tokens <= limit:
            raise
        raise ConfigError(
            f"{where}.model: '{loaded.info.get('model')}' has a context of {limit} tokens, but the prompt takes "
            f"{prompt_len} and {where}.max_new_tokens = {max_new_tokens} more; shorten {where}.prompt, lower "
            "max_new_tokens or choose a model with a longer context"
        ) from None
    new = out[:, inputs["input_ids"].shape[1] :]
    texts = tok.batch_decode(new, skip_special_tokens=True, clean_up_tokenization_spaces=False)
    out: list[str | None] = []
    for text in texts:
        overlong = too_long(text, max_new_tokens, f"{where}.max_new_tokens")
        if overlong:
            loaded.refused += 1
            loaded.last_error = overlong
        out.append(None if overlong else text.strip())
    return out


def _context_length(config: Any) -> int | None:
    """The most positions the (text) model has, from whichever name its config gives it."""
    text = config.get_text_config() if hasattr(config, "get_text_config") else config
    for name in ("max_position_embeddings", "n_positions", "max_sequence_length", "seq_length"):
        value = getattr(text, name, None)
        if isinstance(value, int) and value > 0:
            return value
    return None


def refused_info(loaded: LoadedModel) -> dict[str, Any]:
    """Report info on refused answers, in the keys the stages read (``last_error``), when there were any."""
    if not loaded.refused:
        return {}
    return {"refused_answers": loaded.refused, "last_error": loaded.last_error}


def chat_text(template_owner: Any, messages: list[dict[str, Any]], where: str, model: str, **template_kwargs: Any) -> str:
    """The prompt string for ``messages`` through the model's own chat template."""
    if getattr(template_owner, "chat_template", None) is None:
        tok = getattr(template_owner, "tokenizer", None)
        if tok is not None and getattr(tok, "chat_template", None) is not None:
            template_owner = tok
        else:
            raise ConfigError(
                f"{where}.model: '{model}' has no chat template, so prompts cannot be formatted for it; use an "
                "instruction-tuned (chat) checkpoint"
            )
    return template_owner.apply_chat_template(messages, add_generation_prompt=True, tokenize=False, **template_kwargs)
