"""Cache keys are sound: whatever changes an entry's rows changes its key, and nothing about the machine does.

Two failures matter most for a shared store: a stale entry served after an
input changed, and two machines computing different keys for the same work
(so the store does not share). Each test here changes one input, or one fact
about the machine, and checks the keys.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import pytest

from pipeline.config import load_config
from pipeline.filehash import FileDigests, tree_files
from pipeline.keys import canonical_json, entry_key
from pipeline.plan_reads import recording, unchanged
from pipeline.registry import load_registry
from pipeline.runner import make_runner
from pipeline.stage import StageConfig
from stages import default_registry
from stages.llm_client.selection import BackendChoice
from tests.conftest import cli_env

# ------------------------------------------------------------------ every config field moves its stage's key

#: settings that do not enter the key, and why they cannot change an entry's rows. A new unkeyed field
#: fails the walk below until it is listed here with its reason.
UNKEYED: dict[str, str] = {
    "decode.hdf5_read_timeout_s": "when a hung HDF5 read is given up (the build stops), never what is read",
    "embed.weights_path": "where the file lies; its content is keyed by weights_sha256, checked when it is loaded",
    "visfeat.weights_path": "where the file lies; its content is keyed by weights_sha256, checked when it is loaded",
    "shard_size": "how much finished work a crash can lose",
    "max_failed_fraction": "whether the entry is committed at all; the rows of a committed one are the same",
    "quality_warn_above": "when the entry is warned about",
    "transformers.device": "where the model runs (with dtype 'auto' it also picks the dtype: see the README note)",
    "transformers.batch_size": "prompts per generate() call",
    "openai.base_url": "where the named model is served (documented: the model name is the key)",
    "openai.api_key_env": "which variable holds the credentials",
    "openai.concurrency": "requests in flight",
    "openai.timeout_s": "when one attempt is given up",
    "openai.max_answer_bytes": "when an answer is refused as too long (a failed input, retried)",
    "openai.max_retries": "how often a failed request is retried",
    "openai.backoff_s": "how long between retries",
    "vllm.engine_kwargs": "engine sizing (documented: settings that change answers go in keyed fields)",
    "vllm.concurrency": "engine replicas",
    "vllm.batch_size": "rows per engine batch",
    "vllm.accelerator_type": "which GPU type runs the engines",
    "vllm.job_size": "items per Ray Data job (one journal shard)",
}

#: values for fields whose alternative cannot be guessed from the type and the default: the settings of the
#: field's table that change it, or (settings to compare with, settings that change it)
ALTERNATIVES: dict[str, dict[str, Any] | tuple[dict[str, Any], dict[str, Any]]] = {
    "decode.format": {"format": "mcap"},
    "caption.openai.base_url": {"base_url": "http://localhost:8001/v1"},  # "<default> x" is no URL (a space)
    "triples.openai.base_url": {"base_url": "http://localhost:8001/v1"},
    "decode.extrinsic": {"extrinsic": [[1, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
    "decode.image_topic": {"image_topic": "/camera/image"},
    "decode.pose_topic": {"pose_topic": "/odom"},
    "decode.pose_child_frame": {"pose_child_frame": "camera"},
    "decode.max_frame_gap_s": {"max_frame_gap_s": 2.0},
    "decode.segment_frames": {"segment_frames": "off"},
    "decode.lerobot.camera_key": {"camera_key": "observation.images.front"},
    "decode.lerobot.pose": {"pose": [0, 1, 2]},
    "caption.heuristic.palette": {"palette": {"chair": {"colour": "red", "hue_deg": 5}}},
    "caption.heuristic.rooms": {"rooms": {"office": {"area": "office building", "floor_hue_deg": 3}}},
    "caption.heuristic.floor_saturation": {"floor_saturation": [0.2, 0.5]},
    "caption.transformers.revision": {"revision": "abc123"},
    "caption.vllm.revision": {"revision": "abc123"},
    "triples.transformers.revision": {"revision": "abc123"},
    "triples.vllm.revision": {"revision": "abc123"},
    "triples.transformers.chat_template_kwargs": {"chat_template_kwargs": {"enable_thinking": True}},
    "triples.vllm.chat_template_kwargs": {"chat_template_kwargs": {"enable_thinking": True}},
    "caption.openai.extra_body": {"extra_body": {"top_k": 1}},
    "triples.openai.extra_body": {"extra_body": {"top_k": 1}},
    "graph.relations": {"relations": ["on", "near"]},
    "graph.synonyms": {"synonyms": {"atop": "on"}},
    "graph.entity_aliases": {"entity_aliases": {"couch": "sofa"}},
    "graph.fillers": {"fillers": ["is"]},
    "graph.determiners": {"determiners": ["the"]},
    "embed.num_bases": {"num_bases": 2},
    "embed.weights_sha256": {"weights_path": "w.pt", "weights_sha256": "0" * 64},
    "embed.weights_path": (
        {"weights_path": "w.pt", "weights_sha256": "0" * 64}, {"weights_path": "/elsewhere/w.pt", "weights_sha256": "0" * 64},
    ),
    "visfeat.weights_path": (
        {"weights_path": "w.pth", "weights_sha256": "0" * 64}, {"weights_path": "/elsewhere/w.pth", "weights_sha256": "0" * 64},
    ),
    "caption.vllm.engine_kwargs": {"engine_kwargs": {"max_model_len": 4096}},
    "triples.vllm.engine_kwargs": {"engine_kwargs": {"max_model_len": 4096}},
    "caption.vllm.accelerator_type": {"accelerator_type": "H100"},
    "triples.vllm.accelerator_type": {"accelerator_type": "H100"},
    "visfeat.weights_sha256": {"weights_path": "w.pth", "weights_sha256": "0" * 64},
    "visfeat.norm": {"norm": "batch", "weights_path": "w.pth", "weights_sha256": "0" * 64},
    "visfeat.dim": {"dim": None},
    "project.max_radius": {"max_radius": 2.0},
    "visfeat.max_radius": {"max_radius": 2.0},
}

#: fields with one allowed value (nothing to change them to)
SINGLE_VALUED = {"visfeat.encoder": "the only encoder there is (pattern ^efficientnet-b0$)"}


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, StageConfig)


def _candidates(annotation: Any, default: Any) -> Iterator[Any]:
    """Values of ``annotation`` other than ``default``, most likely valid first."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        for a in args:
            if a is not type(None):
                yield from _candidates(a, default)
        return
    if origin is Literal:
        yield from (v for v in args if v != default)
        return
    if annotation is bool:
        yield not default
    elif annotation is int and isinstance(default, int):
        yield from (default + 1, default - 1, default * 2, 3)
    elif annotation is float and isinstance(default, (int, float)):
        yield from (default * 1.5 + 0.25, default / 2, default + 0.01, 0.5)
    elif annotation is str and isinstance(default, str):
        yield from (default + " x", "other/model")


def _leaf_fields(model: type[StageConfig], path: str) -> Iterator[tuple[str, str, Any]]:
    """(dotted name, field name, its field info) of every setting, nested tables walked."""
    backends = getattr(model, "BACKEND_SPECS", {}) if issubclass(model, BackendChoice) else {}
    for name, info in model.model_fields.items():
        if name in backends or name == "backend" and backends:
            continue
        if _is_model(info.annotation):
            for dotted, leaf, sub in _leaf_fields(info.annotation, f"{path}.{name}"):
                yield dotted, leaf, sub
        else:
            yield f"{path}.{name}", name, info


def _settings_for(table: list[str], value: dict[str, Any]) -> dict[str, Any]:
    """``value`` placed in the (nested) table ``table`` of a stage's settings."""
    out: dict[str, Any] = value
    for part in reversed(table):
        out = {part: out}
    return out


def _key(stage_obj: Any, cfg: StageConfig) -> str:
    return entry_key(
        stage=stage_obj.name,
        code_version=stage_obj.version,
        config=cfg.keyed_dump(),
        schema_version=stage_obj.output.version,
        input_keys={},
        extras=stage_obj.key_extras(cfg),
    )


def _unkeyed_reason(dotted: str) -> str | None:
    """Its entry in UNKEYED, by the longest suffix listed ("caption.transformers.device" -> "transformers.device")."""
    parts = dotted.split(".")
    for n in range(len(parts)):
        reason = UNKEYED.get(".".join(parts[n:]))
        if reason:
            return reason
    return None


def _walk_cases() -> Iterator[tuple[str, Any, dict[str, Any], list[str], str, Any]]:
    registry = default_registry()
    for name in registry.names:
        stage = registry.stage(name)
        model = stage.config_model
        tables: list[tuple[dict[str, Any], list[str], type[StageConfig], str]] = [({}, [], model, name)]
        for backend, spec in getattr(model, "BACKEND_SPECS", {}).items():
            tables.append(({"backend": backend}, [backend], spec.config, f"{name}.{backend}"))
        for base, where, table_model, path in tables:
            for dotted, leaf, info in _leaf_fields(table_model, path):
                if dotted.count(".") > path.count(".") + 1:  # a nested table (decode.lerobot): one level deeper
                    sub = dotted.split(".")[path.count(".") + 1 : -1]
                    yield dotted, stage, base, [*where, *sub], leaf, info
                else:
                    yield dotted, stage, base, where, leaf, info


def test_every_config_field_moves_the_key_or_is_listed_unkeyed() -> None:
    problems = []
    seen_unkeyed = set()
    for dotted, stage, base, where, leaf, info in _walk_cases():
        if dotted in SINGLE_VALUED:
            continue
        extra = info.json_schema_extra
        unkeyed = isinstance(extra, dict) and extra.get("keyed") is False
        reason = _unkeyed_reason(dotted)
        if unkeyed:
            if reason is None:
                problems.append(f"{dotted}: unkeyed without a reason in UNKEYED")
            seen_unkeyed.add(dotted)
        elif reason is not None:
            problems.append(f"{dotted}: listed in UNKEYED but keyed")
        given = ALTERNATIVES.get(dotted)
        compare_with: dict[str, Any] = given[0] if isinstance(given, tuple) else {}
        if given is None:
            default = info.get_default(call_default_factory=True)
            tries = [{leaf: v} for v in _candidates(info.annotation, default)]
        else:
            tries = [given[1] if isinstance(given, tuple) else given]
        base_cfg = stage.config_model.model_validate({**base, **_settings_for(where, compare_with)})
        base_key = _key(stage, base_cfg)
        changed = None
        for value in tries:
            try:
                cfg = stage.config_model.model_validate({**base, **_settings_for(where, {**compare_with, **value})})
            except ValueError:  # pydantic's ValidationError: not a value this field takes
                continue
            if cfg.model_dump() == base_cfg.model_dump():
                continue
            changed = _key(stage, cfg) != base_key
            break
        if changed is None:
            problems.append(f"{dotted}: no other valid value found; add one to ALTERNATIVES")
        elif changed == unkeyed:
            problems.append(f"{dotted}: {'unkeyed but moves' if unkeyed else 'does not move'} the key")
    assert not problems, "\n".join(problems)
    assert len(seen_unkeyed) >= len(UNKEYED), "the walk missed unkeyed fields it should have found"


# ------------------------------------------------------------------ a tiny project of the real stages

PROJECT = """\
[project]
name = "keys"

[scenes.A]
recordings = ["data/a.bin", "data/folder"]

[scenes.B]
recordings = ["data/b*.bin"]

[[scenes.B.per_recording]]
match = "b2.bin"
stages.decode = {{ rate_hz = 2 }}

[stages.caption]
backend = "transformers"

[stages.caption.transformers]
model = "Qwen/Qwen2.5-VL-3B-Instruct"

[stages.embed]
weights_path = "{weights}"
weights_sha256 = "{sha}"
"""


def _project(root: Path) -> Path:
    """Recordings (planning only hashes them), a folder recording with a linked trajectory, a glob, a
    per-recording table, a hub model and an absolute weights path (unkeyed: only its sha256 is keyed)."""
    data = root / "data"
    (data / "folder" / "t0").mkdir(parents=True)
    (data / "elsewhere" / "t1").mkdir(parents=True)
    (data / "a.bin").write_bytes(b"recording a" * 100)
    (data / "b1.bin").write_bytes(b"recording b1")
    (data / "b2.bin").write_bytes(b"recording b2")
    (data / "folder" / "t0" / "0.jpg").write_bytes(b"frame 0")
    (data / "elsewhere" / "t1" / "0.jpg").write_bytes(b"frame 1")
    (data / "folder" / "t1").symlink_to("../elsewhere/t1")
    weights = root / "w.pt"
    weights.write_bytes(b"weights")
    sha = hashlib.sha256(weights.read_bytes()).hexdigest()
    (root / "hyperdcm.toml").write_text(PROJECT.format(weights=weights, sha=sha))
    return root


def _plan_keys(config: Path, overrides: tuple[str, ...] = ()) -> dict[str, str]:
    registry = load_registry(default_registry(), [])
    loaded = load_config(config, overrides, registry.names)
    return {f"{n.stage}[{n.unit.scene}:{n.unit.recording}]": n.key for n in make_runner(loaded, registry).plan("extract").nodes}


_KEYS_SCRIPT = """\
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from tests.test_key_soundness import _plan_keys
print(json.dumps(_plan_keys(Path(sys.argv[1]))))
"""


def _keys_in_subprocess(config: str, cwd: Path, state: Path, **env: str) -> dict[str, str]:
    repo = str(Path(__file__).resolve().parents[1])
    out = subprocess.run(
        [sys.executable, "-c", _KEYS_SCRIPT, config, repo],
        cwd=cwd,
        env=cli_env(HYPERDCM_STATE_DIR=str(state), **env),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_keys_do_not_depend_on_the_machine(tmp_path: Path) -> None:
    """Hash seed, time zone, locale, home, user, working directory, the project's path (a copy, a link)."""
    root = _project(tmp_path / "proj")
    here = _plan_keys(root / "hyperdcm.toml")
    assert len(here) == 4 * 7 and len(set(here.values())) == len(here)
    copy = tmp_path / "machine2" / "somewhere" / "proj"
    shutil.copytree(root, copy, symlinks=True)
    link = tmp_path / "linked"
    link.symlink_to(root)
    away = tmp_path / "away"
    away.mkdir()
    runs = [
        ("hash seed, TZ, locale", str(root / "hyperdcm.toml"), root,
         dict(PYTHONHASHSEED="12345", TZ="Asia/Kolkata", LANG="de_DE.UTF-8", LC_ALL="tr_TR.UTF-8")),
        ("home and user", "hyperdcm.toml", root, dict(PYTHONHASHSEED="7", HOME=str(away), USER="someone", LOGNAME="someone")),
        ("another working directory", str(root / "hyperdcm.toml"), away, {}),
        ("a copy at another path", "hyperdcm.toml", copy, {}),
        ("through a linked project path", str(link / "hyperdcm.toml"), away, {}),
    ]  # fmt: skip
    for what, config, cwd, env in runs:
        there = _keys_in_subprocess(config, cwd, tmp_path / f"state-{len(what)}", **env)
        assert there == here, what


def test_set_spelling_of_one_value_gives_one_key(tmp_path: Path) -> None:
    config = _project(tmp_path / "proj") / "hyperdcm.toml"

    def keys(*overrides: str) -> dict[str, str]:
        return _plan_keys(config, overrides)

    default = keys()
    for same in ("project.curvature=1", "project.curvature=1.0", 'project.curvature="1"', "stages.project.curvature=1e0"):
        assert keys(same) == default, same
    for same in ("embed.dim=128.0", 'embed.dim="128"'):
        assert keys(same) == default, same
    assert keys('decode.crop_aspect="4:3"') == keys(f"decode.crop_aspect={4 / 3!r}") == default
    moved = keys("project.curvature=2")
    changed = {k for k in default if moved[k] != default[k]}
    assert changed == {k for k in default if k.startswith("project[")}  # only the project stage, nothing upstream
    assert keys("decode.crop_aspect=1.3333") != default


def test_adding_a_recording_to_a_scene_keeps_the_others_keys(tmp_path: Path) -> None:
    root = _project(tmp_path / "proj")
    before = _plan_keys(root / "hyperdcm.toml")
    (root / "data" / "b3.bin").write_bytes(b"recording b3")  # the glob of scene B now finds it
    after = _plan_keys(root / "hyperdcm.toml")
    assert {k: v for k, v in after.items() if "b3.bin" not in k} == before
    assert len(after) == len(before) + 7


def test_a_moved_store_is_all_hits(toy_project: Path) -> None:
    registry = load_registry(default_registry(), ["tests.toy_stages"])
    loaded = load_config(toy_project / "hyperdcm.toml", (), registry.names)
    runner = make_runner(loaded, registry)
    runner.run(runner.plan("toy"))
    (toy_project / "artifacts").rename(toy_project / "moved")
    from pipeline.store import open_store

    moved = make_runner(loaded, registry, store=open_store(loaded.config.store, toy_project, toy_project / "moved"))
    plan = moved.plan("toy")
    assert plan.nodes and all(n.status == "HIT" for n in plan.nodes), [(n.label, n.reason) for n in plan.nodes]


# ------------------------------------------------------------------ folder recordings with linked sub-folders


def _old_tree_digest(root: Path, digests: FileDigests) -> str:
    """The recipe before linked folders were followed (``Path.rglob`` stops at links)."""
    h = hashlib.sha256()
    for p in sorted(p for p in root.rglob("*") if p.is_file()):
        d, _ = digests.digest(p)
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + d.encode() + b"\n")
    return h.hexdigest()


def _processed_folder(root: Path) -> Path:
    (root / "rec" / "traj0").mkdir(parents=True)
    (root / "rec" / "traj0" / "0.jpg").write_bytes(b"a")
    (root / "rec" / "traj0" / "traj_data.pkl").write_bytes(b"p0")
    (root / "pool" / "traj1").mkdir(parents=True)
    (root / "pool" / "traj1" / "0.jpg").write_bytes(b"b")
    (root / "pool" / "traj1" / "traj_data.pkl").write_bytes(b"p1")
    (root / "rec" / "traj1").symlink_to(root / "pool" / "traj1")
    return root / "rec"


def test_a_linked_trajectory_folder_is_part_of_the_recording_digest(tmp_path: Path) -> None:
    rec = _processed_folder(tmp_path)
    digests = FileDigests(tmp_path / "state")
    first, size = digests.tree_digest(rec)
    assert size == 6  # both trajectories' files, the linked one included
    (tmp_path / "pool" / "traj1" / "0.jpg").write_bytes(b"B")  # the linked trajectory changes
    second, _ = digests.tree_digest(rec)
    assert second != first, "a changed linked trajectory kept the recording's digest (a stale decode entry)"
    (tmp_path / "pool" / "traj1" / "1.jpg").write_bytes(b"c")  # it gains a frame
    assert digests.tree_digest(rec)[0] != second


def test_a_link_loop_in_a_recording_folder_ends(tmp_path: Path) -> None:
    rec = _processed_folder(tmp_path)
    (rec / "traj0" / "up").symlink_to("..")  # back to rec: followed, it would never end
    files, _ = tree_files(rec)
    assert sorted(p.relative_to(rec).as_posix() for p in files) == [
        "traj0/0.jpg", "traj0/traj_data.pkl", "traj1/0.jpg", "traj1/traj_data.pkl",
    ]  # fmt: skip
    (rec / "again").symlink_to(tmp_path / "pool" / "traj1")  # a second link to one folder: two trajectories
    assert len(tree_files(rec)[0]) == 6


def test_folders_without_links_keep_their_digest(tmp_path: Path) -> None:
    """Following links must not move the key of any folder recording that has none."""
    rec = tmp_path / "rec"
    for rel, data in {"a/0.jpg": b"1", "a-b/0.jpg": b"2", "a/b/c.txt": b"3", ".hidden": b"4", "z.pkl": b"5"}.items():
        (rec / rel).parent.mkdir(parents=True, exist_ok=True)
        (rec / rel).write_bytes(data)
    (rec / "empty").mkdir()
    (rec / "file-link").symlink_to(rec / "z.pkl")  # a linked file was always followed
    digests = FileDigests(tmp_path / "state")
    assert digests.tree_digest(rec)[0] == _old_tree_digest(rec, digests)


def test_a_frame_added_to_a_linked_trajectory_is_seen_by_the_rerun_record(tmp_path: Path) -> None:
    rec = _processed_folder(tmp_path)
    (tmp_path / "pool" / "traj1" / "images").mkdir()  # a folder inside the linked one
    (tmp_path / "pool" / "traj1" / "images" / "0.png").write_bytes(b"x")
    with recording() as reads:
        FileDigests(tmp_path / "state").tree_digest(rec)
    assert unchanged(reads)
    (tmp_path / "pool" / "traj1" / "images" / "1.png").write_bytes(b"new frame")
    assert not unchanged(reads), "a rerun would have replayed the old answer"


def test_a_changed_linked_trajectory_rebuilds_decode(tmp_path: Path) -> None:
    root = _project(tmp_path / "proj")
    before = _plan_keys(root / "hyperdcm.toml")
    (root / "data" / "elsewhere" / "t1" / "0.jpg").write_bytes(b"frame 1, replaced")
    after = _plan_keys(root / "hyperdcm.toml")
    moved = {k for k in before if before[k] != after[k]}
    assert moved == {k for k in before if k.endswith("[A:data/folder]")}


# ------------------------------------------------------------------ known gaps outside the pipeline package


def test_local_model_weights_replaced_with_the_same_size_move_the_key(tmp_path: Path) -> None:
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    model = tmp_path / "my-vlm"
    model.mkdir()
    (model / "config.json").write_text(json.dumps({"model_type": "llava", "hidden_size": 8}))
    (model / "model.safetensors").write_bytes(b"\0" * 64)
    extra = f'\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "{model}"\n'
    root = project(tmp_path / "proj", [jpeg(synthetic_scene(0))], extra)

    def key() -> str:
        return next(n.key for n in runner(root).plan("caption").nodes if n.stage == "caption")

    first = key()
    (model / "model.safetensors").write_bytes(b"\1" * 64)  # fine-tuned weights: same shapes, same size
    assert key() != first


def test_a_relative_local_model_folder_gives_one_key_from_any_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    extra = '\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "models/vlm"\n'
    root = project(tmp_path / "proj", [jpeg(synthetic_scene(0))], extra)
    (root / "models" / "vlm").mkdir(parents=True)
    (root / "models" / "vlm" / "config.json").write_text(json.dumps({"model_type": "llava"}))

    def key() -> str:
        return next(n.key for n in runner(root).plan("caption").nodes if n.stage == "caption")

    monkeypatch.chdir(root)
    here = key()
    monkeypatch.chdir(tmp_path)
    assert key() == here


def test_one_model_folder_at_two_absolute_paths_gives_one_key(tmp_path: Path) -> None:
    """A store machines share: the same weights under /home/a/vlm and /data/vlm are one entry (the
    fingerprint keys them), and the manifest still says where this machine read them."""
    from tests.caption_plugin import jpeg, project, runner, synthetic_scene

    def model_at(folder: Path, weights: bytes) -> Path:
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"model_type": "llava", "hidden_size": 8}))
        (folder / "model.safetensors").write_bytes(weights)
        return folder

    def key(model: Path) -> str:
        extra = f'\n[stages.caption]\nbackend = "transformers"\n[stages.caption.transformers]\nmodel = "{model}"\n'
        root = project(tmp_path / f"proj-{model.parent.name}", [jpeg(synthetic_scene(0))], extra)
        return next(n.key for n in runner(root).plan("caption").nodes if n.stage == "caption")

    alice = key(model_at(tmp_path / "alice" / "vlm", b"\0" * 64))
    assert key(model_at(tmp_path / "bob" / "weights-copy", b"\0" * 64)) == alice
    assert key(model_at(tmp_path / "carol" / "vlm", b"\1" * 64)) != alice


def test_canonical_json_is_the_same_for_equal_values() -> None:
    # what `--set` and TOML can spell differently: int/float, dict order, tuples and lists, sets
    assert canonical_json({"a": 1, "b": (1.0, 2), "c": {3, 1, 2}}) == canonical_json({"c": [1, 2, 3], "b": [1, 2], "a": 1.0})
    assert canonical_json({"x": 0.1 + 0.2}) != canonical_json({"x": 0.3})  # different floats stay different
    assert canonical_json({"x": True}) != canonical_json({"x": 1})  # a boolean is no number


# ------------------------------------------------------------------ scene and recording tables over nested tables

LAYERS = """
[scenes.A.stages.caption.transformers]
max_new_tokens = 64

[scenes.A.stages.graph]
synonyms = { atop = "on" }

[stages.decode.lerobot]
camera_key = "observation.images.front"

[[scenes.B.per_recording]]
match = "b1.bin"
stages.decode.lerobot.state_key = "observation.pose"
"""


def test_a_scene_setting_one_key_of_a_nested_table_keeps_the_others(tmp_path: Path) -> None:
    """``[scenes.A.stages.caption.transformers] max_new_tokens = 64`` must not drop the project's model."""
    root = _project(tmp_path / "proj")
    config = root / "hyperdcm.toml"
    config.write_text(config.read_text() + LAYERS)
    registry = load_registry(default_registry(), [])

    def runner(*overrides: str):  # type: ignore[no-untyped-def]
        return make_runner(load_config(config, overrides, registry.names), registry)

    r = runner("caption.transformers.model=my-org/tuned-vlm")
    caption = r.stage_config("caption", "A", "data/a.bin")[0].active
    assert (caption.model, caption.max_new_tokens) == ("my-org/tuned-vlm", 64)
    assert r.stage_config("caption", "B", "data/b1.bin")[0].active.max_new_tokens == 128  # scene B: the project's
    b1, b2 = (r.stage_config("decode", "B", f"data/{b}.bin")[0].lerobot for b in ("b1", "b2"))
    assert (b1.camera_key, b1.state_key) == ("observation.images.front", "observation.pose")
    assert (b2.camera_key, b2.state_key) == ("observation.images.front", "observation.state")
    assert r.stage_config("graph", "A", "data/a.bin")[0].synonyms == {"atop": "on"}  # a value that is a table: replaced

    def caption_key(*overrides: str) -> str:
        return next(n.key for n in runner(*overrides).plan("caption", ["A"]).nodes if n.stage == "caption")

    assert caption_key("caption.transformers.model=my-org/tuned-vlm") != caption_key(), (
        "the project's model changed, scene A's captions kept their key"
    )
