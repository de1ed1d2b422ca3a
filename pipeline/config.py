"""The project config (``hyperdcm.toml``) and ``--set`` overrides.

The file names the scenes with their recordings and holds each stage's
settings. Every table is validated by a pydantic model that rejects unknown
keys; errors come out as one line naming the file and the dotted field.
"""

from __future__ import annotations

import errno
import fnmatch
import glob
import os
import re
import stat
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any, Literal, Optional

from pydantic import BaseModel, Field, ValidationError, field_validator

from pipeline.errors import ConfigError, UnknownSceneError
from pipeline.home import expand_home
from pipeline.plan_reads import saw_file, saw_glob
from pipeline.executors.settings import ExecutorSettings
from pipeline.strict import StrictModel
from pipeline.train_settings import TrainSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

CONFIG_NAME = "hyperdcm.toml"
# Scene ids name files and folders (checkpoints, reports): no separators, no leading dot.
SCENE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


class ProjectMeta(StrictModel):
    name: str = "hyperdcm-project"
    # Modules that add stages: each defines STAGE_SPECS (and optionally TARGETS)
    # like the `stages` package does.
    plugins: list[str] = Field(default_factory=list)


class StoreSettings(StrictModel):
    # a directory (relative to this file), or s3://bucket/prefix (see pipeline/storage/s3.py)
    path: str = "artifacts"
    lock: Literal["flock", "soft"] = "flock"
    lock_timeout_s: float = Field(6 * 3600.0, gt=0)
    soft_lock_stale_after_s: float = Field(60.0, gt=0)
    # how long a reader's or writer's lease outlives its last heartbeat (gc keeps leased entries)
    lease_ttl_s: float = Field(120.0, gt=0)
    # S3-compatible server for s3:// stores, e.g. "http://127.0.0.1:9000"; HYPERDCM_S3_ENDPOINT overrides it,
    # AWS_ENDPOINT_URL(_S3) applies when neither is set. Region likewise (HYPERDCM_S3_REGION, AWS_REGION).
    s3_endpoint: Optional[str] = None
    s3_region: Optional[str] = None

    @field_validator("path")
    @classmethod
    def _no_nul(cls, value: str) -> str:
        if "\x00" in value:  # a path no file system takes: `cache ls` listed "0 entries" of a store it never found
            raise ValueError("contains a NUL character; remove it from the path")
        return value


class RecordingSettings(StrictModel):
    """Stage settings for the recordings of a scene that ``match`` names."""

    # a glob matched against the recording as listed (after expansion, relative to the config file) and
    # against its file name: "stereo_*.bag", "data/A/run2.mcap"
    match: str = Field(min_length=1)
    stages: dict[str, dict[str, Any]] = Field(default_factory=dict)


class SceneConfig(StrictModel):
    # Files or directories; relative paths are relative to the config file,
    # and glob patterns expand (sorted) when the pipeline plans.
    recordings: list[str] = Field(min_length=1)
    description: str = ""
    # layered over [stages.X] for this scene's recordings, then the matching per_recording tables in order;
    # they enter only those recordings' entry keys
    stages: dict[str, dict[str, Any]] = Field(default_factory=dict)
    per_recording: list[RecordingSettings] = Field(default_factory=list)


class ProjectConfig(StrictModel):
    project: ProjectMeta = ProjectMeta()
    store: StoreSettings = StoreSettings()
    scenes: dict[str, SceneConfig] = Field(default_factory=dict)
    stages: dict[str, dict[str, Any]] = Field(default_factory=dict)
    # where `run` builds entries (local or Ray); never part of a key
    executor: ExecutorSettings = ExecutorSettings()
    # `train` settings that never enter a run id (experiment logging)
    train: TrainSettings = TrainSettings()

    @field_validator("scenes")
    @classmethod
    def _safe_scene_ids(cls, scenes: dict[str, SceneConfig]) -> dict[str, SceneConfig]:
        for sid in scenes:
            if not SCENE_ID.fullmatch(sid):
                raise ValueError(
                    f"scene id {sid!r} is not allowed: use 1-64 letters, digits, '_' or '-', starting with a letter or digit"
                )
        return scenes


def format_validation_error(
    exc: ValidationError, where: str, prefix: str = "", origin: Callable[[list[str]], str | None] | None = None
) -> str:
    """One line naming the first bad field; ``origin`` maps its dotted path to the ``--set`` that gave it, if one did."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in (prefix, *err["loc"]) if p != "")
    came_from = origin(loc.split(".")) if origin is not None else None
    if came_from is not None:  # the file does not hold the value: naming it sent the user to the wrong place
        where = came_from
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key '{loc}'; remove it or check its spelling"
    if err["type"] == "missing":
        return f"{where}: '{loc}' is required"
    got = err.get("input")
    shown = "" if isinstance(got, (dict, list)) else f" (got {got!r})"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{where}: '{loc}': {err['msg']}{shown}{more}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``stages.decode.rate_hz=2`` -> (["stages","decode","rate_hz"], 2); values are TOML literals."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value, e.g. --set stages.decode.rate_hz=2")
    key, raw = text.split("=", 1)
    parts = [p.strip() for p in key.strip().split(".")]
    if not any(parts):
        raise ConfigError(f"--set {text!r}: empty key")
    if not all(parts):  # "a..b" or ".x": dropping the gap would set a field the user did not name
        raise ConfigError(f"--set {text!r}: the key has an empty part; write it as section.field, e.g. stages.decode.rate_hz=2")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # bare words are strings: --set stages.caption.backend=openai
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise ConfigError(f"--set {text!r}: the value cannot be read ({exc})") from None
    return parts, value


def override_of(
    set_paths: Sequence[tuple[list[str], str]], loc: list[str], file_data: Mapping[str, Any] | None = None, where: str = CONFIG_NAME
) -> str | None:
    """``--set 'TEXT'`` when the last of ``set_paths`` (dotted path, text) that reaches ``loc`` (a dotted path
    into the config, a table above it or a field below it) gave the value; None when the file did.

    A ``--set`` of a field below ``loc`` gave only part of it: where ``file_data`` (the file as read, before
    the ``--set`` options) holds ``loc`` too, the error is in the two together (a table's check of one field
    against another), and both are named: ``hyperdcm.toml and --set 'TEXT'``."""
    for parts, text in reversed(set_paths):
        n = min(len(parts), len(loc))
        if parts[:n] == loc[:n]:
            if len(parts) > len(loc) and file_data is not None and _file_gives_part(file_data, loc, [p for p, _ in set_paths]):
                return f"{where} and --set {text!r}"
            return f"--set {text!r}"
    return None


def _file_gives_part(data: Mapping[str, Any], loc: list[str], set_parts: Sequence[list[str]]) -> bool:
    """Whether ``data`` holds a value under ``loc`` that no ``--set`` path replaces."""
    node: Any = data
    for part in loc:
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    stack: list[tuple[list[str], Any]] = [(loc, node)]
    while stack:
        path, value = stack.pop()
        if any(p == path[: len(p)] for p in set_parts):
            continue
        if not isinstance(value, Mapping) or not value:
            return True
        stack.extend(([*path, str(k)], v) for k, v in value.items())
    return False


def with_stage_prefix(parts: list[str], stage_names: Sequence[str]) -> list[str]:
    """``decode.rate_hz`` is short for ``stages.decode.rate_hz``. A stage named like a top-level table (the
    ``project`` stage and ``[project]``) keeps the shorthand for its own fields; a field of the table
    (``project.name``, ``project.plugins``) is the table's, as written."""
    if parts[0] not in stage_names:
        return parts
    table = ProjectConfig.model_fields.get(parts[0])
    model = table.annotation if table is not None else None
    if len(parts) > 1 and isinstance(model, type) and issubclass(model, BaseModel) and parts[1] in model.model_fields:
        return parts
    return ["stages", *parts]


def apply_overrides(data: dict[str, Any], overrides: Sequence[str], stage_names: Sequence[str]) -> dict[str, Any]:
    out = _deep_copy(data)
    for text in overrides:
        parts, value = parse_override(text)
        parts = with_stage_prefix(parts, stage_names)  # shorthand: decode.rate_hz=2
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {text!r}: '{p}' is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def _deep_copy(d: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in d.items()}


def find_config(start: Path | None = None) -> Path | None:
    env = os.environ.get("HYPERDCM_CONFIG")
    if env:
        return Path(env)
    here = (start or Path.cwd()).resolve()
    for d in (here, *here.parents):
        saw_file(d / CONFIG_NAME)  # a config written nearer later is found instead
        if (d / CONFIG_NAME).is_file():
            return d / CONFIG_NAME
    return None


def _is_descriptor_path(path: Path) -> bool:
    """/dev/fd/N or /proc/<pid>/fd/N: a shell's process substitution, not a file in a project folder."""
    parent = path.parent.as_posix()
    return parent in ("/dev/fd", "/proc/self/fd") or bool(re.fullmatch(r"/proc/\d+/fd", parent))


#: how long a config given as a named pipe may take to see its writer
PIPE_WAIT_S = 10.0


#: what each named pipe gave: it can be read once, and a command reads its config more than once
_pipe_texts: dict[str, bytes] = {}


def _read_pipe(path: Path) -> bytes:
    """The bytes written to the FIFO ``path`` (``-c <(envsubst < tmpl.toml)``); an error when no process
    writes to it within ``PIPE_WAIT_S``, where a plain open() would wait for one for ever."""
    key = os.path.abspath(path)
    if key not in _pipe_texts:
        _pipe_texts[key] = _drain_pipe(path)
    return _pipe_texts[key]


def _drain_pipe(path: Path) -> bytes:
    import threading

    opened = threading.Event()
    got: list[bytes | BaseException] = []

    def read() -> None:
        try:
            # a blocking open returns once a process opens the pipe to write, on every POSIX system; a select() on
            # a non-blocking one waits for that writer on Linux only: POSIX lets it say "readable" at once (macOS
            # does), and the read then gives end of file, an empty config instead of the writer's
            with open(path, "rb") as f:
                opened.set()
                got.append(f.read())
        except BaseException as exc:  # handed to the caller, whose handlers name the file
            got.append(exc)
        finally:
            opened.set()

    reader = threading.Thread(target=read, name=f"read {path}", daemon=True)
    reader.start()
    if not opened.wait(PIPE_WAIT_S):
        try:  # lets the reader's open return (at end of file), so that no thread is left waiting on the pipe
            os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass
        # and waits for it: a reader woken late shares the pipe with the next read's, and took a later writer's text
        reader.join(1.0)
        raise ConfigError(
            f"{path}: a named pipe that no process wrote to in {PIPE_WAIT_S:.0f} s; start its writer first, "
            "or write the config to a file"
        )
    reader.join()
    if isinstance(got[0], BaseException):
        raise got[0]
    return got[0]


def read_toml(path: Path) -> dict[str, Any]:
    saw_file(path)
    try:
        kind = os.stat(path).st_mode
    except (OSError, ValueError):
        kind = None  # open() below names what is wrong
    if kind is not None and not (stat.S_ISREG(kind) or stat.S_ISDIR(kind) or stat.S_ISFIFO(kind)):
        # /dev/null reads as an empty config, a terminal waits for typing
        what = "a socket" if stat.S_ISSOCK(kind) else "a device"
        raise ConfigError(f"{path}: {what}, not a config file; write the config to a file and give its path")
    try:
        # utf-8-sig: Windows editors (Notepad) start UTF-8 files with a byte-order mark, which tomllib
        # refuses as "Invalid statement (at line 1, column 1)" although the text is fine
        text = _read_pipe(path) if kind is not None and stat.S_ISFIFO(kind) else path.read_bytes()
        return tomllib.loads(text.decode("utf-8-sig"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found; run `hyperdcm-pipe init` to write one") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file; give the path of its hyperdcm.toml") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the config file ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); TOML files must be UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except ValueError as exc:  # tomllib lets some out, e.g. an integer of more digits than Python converts
        raise ConfigError(f"{path}: a value cannot be read ({exc})") from None
    except RecursionError:  # tomllib recurses once per level of nested arrays or inline tables
        raise ConfigError(f"{path}: arrays or tables nested too deep to read; flatten them") from None


def plugin_names(raw: Mapping[str, Any], path: Path) -> list[str]:
    """``[project] plugins`` of a config file not validated yet: the stages they add are what it is validated against."""
    project = raw.get("project", {})
    plugins = project.get("plugins", []) if isinstance(project, dict) else []
    # a bare string would be taken letter by letter, "" and ".x" are no module names importlib takes
    if not isinstance(plugins, list) or not all(
        isinstance(p, str) and p and all(part.isidentifier() for part in p.split(".")) for p in plugins
    ):
        raise ConfigError(
            f"{path}: 'project.plugins': expected a list of module names, e.g. plugins = [\"mypackage.mystages\"] (got {plugins!r})"
        )
    return list(plugins)


def _exists(path: Path, pattern: bool) -> bool:
    """Whether ``path`` exists; OSError for a name longer than the file system allows, and for a loop of links
    unless ``path`` is a pattern's literal name (the pattern then matches no file, an error naming it too).

    Not Path.exists: it says False for a loop (and from Python 3.13 for a name too long), so a recording that
    no file system can look up was planned and failed in decode as "cannot read the recording", advising read
    access, where a pattern or a scene's other recordings were refused naming ``scenes.<id>.recordings``.
    """
    saw_file(path)  # a loop fixed, or a file arriving, changes what this answers
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ENAMETOOLONG or (exc.errno == errno.ELOOP and not pattern):
            raise
        return False
    except ValueError:
        return False
    return True


class LoadedConfig:
    """A validated project config plus where it came from."""

    def __init__(
        self,
        config: ProjectConfig,
        path: Path | None,
        raw: dict[str, Any],
        overridden_stages: Sequence[str] = (),
        stage_overrides: Sequence[str] = (),
        override_paths: Sequence[tuple[list[str], str]] = (),
        file_raw: dict[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.path = path
        self.raw = raw
        #: the file as read, before the ``--set`` options (None: the same as ``raw``)
        self.file_raw = raw if file_raw is None else file_raw
        #: stages whose ``[stages.X]`` table a ``--set`` changed: validated even when the command does not plan them
        self.overridden_stages = list(overridden_stages)
        #: those ``--set`` texts as given: a command this one tells the user to run must repeat them, or it
        #: builds the entries of another config
        self.stage_overrides = tuple(stage_overrides)
        #: every ``--set`` as (the dotted path it sets, its text), for :meth:`override_of`
        self.override_paths = list(override_paths)

    def override_of(self, loc: list[str]) -> str | None:
        """:func:`override_of` with this config's ``--set`` options."""
        return override_of(self.override_paths, loc, self.file_raw, self.where)

    @property
    def base_dir(self) -> Path:
        """The folder relative paths in the config start from: the config's own, or the working directory
        for a config that has no folder of its own (none given, or ``-c <(...)``, whose /dev/fd/N has no data)."""
        return self.project_file.parent

    @property
    def project_file(self) -> Path:
        """The config file that stands for this project (its run pins are named after it): the one given, or the
        working directory's for none or for ``-c <(...)``, whose /dev/fd/63 every such config shares (and a gc
        from one project took another's pins for its own, and removed what only the other one reaches)."""
        if self.path is None or _is_descriptor_path(self.path):
            return Path.cwd() / CONFIG_NAME
        return self.path

    @property
    def where(self) -> str:
        return str(self.path) if self.path else CONFIG_NAME

    def scene_ids(self, wanted: Sequence[str] | None = None) -> list[str]:
        """The scenes ``wanted`` names (``A,C``, repeated options, or ``A..C``, a range in the config's
        order), in the order given; every declared scene when none."""
        declared = list(self.config.scenes)
        if not wanted:
            return declared
        have = ", ".join(declared) or "none"
        out = []
        for item in wanted:
            for s in (p.strip() for p in item.split(",")):
                if not s:
                    continue
                lo, dots, hi = s.partition("..")
                for end in (lo, hi) if dots else (s,):
                    if end not in self.config.scenes:
                        part = f" in '{s}'" if dots else ""
                        raise UnknownSceneError(f"scene '{end}'{part} is not declared in {self.where} (declared: {have})")
                if not dots:
                    out.append(s)
                    continue
                i, j = declared.index(lo), declared.index(hi)
                if i > j:
                    raise UnknownSceneError(f"scene range '{s}' runs backwards in the config's order ({have})")
                out += declared[i : j + 1]
        return out

    def recordings(self, scene: str) -> list[tuple[str, Path]]:
        """(label as written, resolved path) for each recording of ``scene``, each file once.

        Patterns may overlap (``data/*.mcap`` and ``data/a.mcap``): a file they both name is
        one recording, under its first label; counted twice, its frames would be trained and
        tested on twice.
        """
        out: list[tuple[str, Path]] = []
        for item in self.config.scenes[scene].recordings:
            if "\x00" in item:  # no file system takes it; os and glob raise ValueError from deep inside
                raise ConfigError(
                    f"{self.where}: scenes.{scene}.recordings: {item!r} contains a NUL character; remove it from the path"
                )
            p = expand_home(item, f"scenes.{scene}.recordings")
            full = p if p.is_absolute() else self.base_dir / p
            try:
                out += self._expand(scene, item, full)
            except OSError as exc:  # a component too long for the file system, a loop of links
                raise ConfigError(
                    f"{self.where}: scenes.{scene}.recordings: '{item}' cannot be looked up ({exc.strerror or exc}); fix the path"
                ) from None
        seen: set[str] = set()
        unique = []
        for label, path in out:
            try:
                where = os.path.realpath(path, strict=False)
            except OSError:  # looked up again by decode, which names the file and the error
                where = os.path.abspath(path)
            if where not in seen:
                seen.add(where)
                unique.append((label, path))
        return unique

    def _expand(self, scene: str, item: str, full: Path) -> list[tuple[str, Path]]:
        """(label, path) of the files one ``recordings`` item names: itself, or a pattern's matches."""
        if not glob.has_magic(item):
            _exists(full, pattern=False)  # OSError for a file no file system can look up
            return [(item, full)]
        if _exists(full, pattern=True):  # a file named with brackets ("run [final].mcap") is that file
            return [(item, full)]
        matches = sorted(glob.glob(str(full)))
        saw_glob(str(full), matches)
        if not matches:
            raise ConfigError(
                f"{self.where}: scenes.{scene}.recordings: pattern '{item}' matches no file; "
                "generate the data (e.g. `hyperdcm-pipe sim generate`) or fix the pattern"
            )
        out = []
        for m in matches:
            mp = Path(m)
            out.append((mp.relative_to(self.base_dir).as_posix() if mp.is_relative_to(self.base_dir) else m, mp))
        return out

    def stage_settings(
        self, stage: str, scene: str | None = None, recording: str | None = None, model: type[BaseModel] | None = None
    ) -> dict[str, Any]:
        """``[stages.<stage>]``, with the scene's and the matching per-recording tables layered on top.

        ``model``: the stage's config model. Its nested tables (``[stages.caption.transformers]``,
        ``[stages.decode.lerobot]``) are then layered key by key too, so a scene that sets one key of
        such a table keeps the others from below; without it a scene's table replaced the whole table
        below, and a project-wide ``model`` fell back to the default for that scene without a word.
        A setting whose value is a table of its own (``synonyms``, ``palette``) is replaced whole.
        """
        out = dict(self.config.stages.get(stage, {}))
        if scene is None:
            return out
        sc = self.config.scenes[scene]
        out = _layer(out, sc.stages.get(stage, {}), model)
        if recording is not None:
            for table in sc.per_recording:
                if recording_matches(table.match, recording):
                    out = _layer(out, table.stages.get(stage, {}), model)
        return out

    def settings_origin(self, stage: str, scene: str, recording: str | None = None, key: str | None = None) -> str:
        """The table a unit's setting ``key`` of ``stage`` comes from (the last layer that sets it), for error
        messages: ``scenes.A.per_recording[0].stages.decode``; without ``key``, every layer that applies."""
        sc = self.config.scenes[scene]
        layers = [(f"stages.{stage}", self.config.stages.get(stage, {}))]
        if stage in sc.stages:
            layers.append((f"scenes.{scene}.stages.{stage}", sc.stages[stage]))
        for i, table in enumerate(sc.per_recording):
            if recording is not None and stage in table.stages and recording_matches(table.match, recording):
                layers.append((f"scenes.{scene}.per_recording[{i}].stages.{stage}", table.stages[stage]))
        if key is not None:
            setting = [name for name, table in layers if key in table]
            if setting:  # a dotted path the user can find in the file; a missing key has no layer
                return setting[-1]
        return " + ".join(name for name, _ in layers)


def _layer(below: Mapping[str, Any], above: Mapping[str, Any], model: type[BaseModel] | None) -> dict[str, Any]:
    """``above`` over ``below``: a key of ``above`` wins, except that a nested table of ``model`` is layered
    key by key (recursively)."""
    out = dict(below)
    fields = model.model_fields if model is not None else {}
    for key, value in above.items():
        info = fields.get(key)
        sub = info.annotation if info is not None else None
        nested = isinstance(sub, type) and issubclass(sub, BaseModel)
        if nested and isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _layer(out[key], value, sub)
        else:
            out[key] = value
    return out


def recording_matches(pattern: str, recording: str) -> bool:
    """A per-recording table's ``match`` against a recording as listed: the whole path or the file name."""
    return fnmatch.fnmatchcase(recording, pattern) or fnmatch.fnmatchcase(PurePosixPath(recording).name, pattern)


def load_config(path: Path | None, overrides: Sequence[str] = (), stage_names: Sequence[str] = ()) -> LoadedConfig:
    # absolute (not resolved: a linked project keeps its name): the store, recordings and every path printed
    # are found from the config's folder, and `-c h.toml` must print /abs/artifacts as the search would
    path = Path(os.path.abspath(path)) if path else None
    raw = read_toml(path) if path else {}
    data = apply_overrides(raw, overrides, stage_names)
    where = str(path) if path else CONFIG_NAME
    set_paths = [(with_stage_prefix(parse_override(t)[0], stage_names), t) for t in overrides]
    try:
        cfg = ProjectConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, where, origin=lambda loc: override_of(set_paths, loc, raw, where))) from None

    def named(loc: list[str]) -> str:  # the --set that gave a table, or the file
        return override_of(set_paths, loc, raw, where) or where

    unknown = [s for s in cfg.stages if stage_names and s not in stage_names]
    if unknown:
        raise ConfigError(
            f"{named(['stages', unknown[0]])}: unknown stage '[stages.{unknown[0]}]'; known stages: {', '.join(stage_names)}"
        )
    # checked whichever executor runs: a typo here was found only by the first run on Ray, maybe on a cluster
    unknown = [s for s in cfg.executor.ray.stages if stage_names and s not in stage_names]
    if unknown:
        raise ConfigError(
            f"{named(['executor', 'ray', 'stages', unknown[0]])}: unknown stage '[executor.ray.stages.{unknown[0]}]'; "
            f"known stages: {', '.join(stage_names)}"
        )
    for scene_id, sc in cfg.scenes.items():
        tables = [(f"scenes.{scene_id}.stages", sc.stages)] + [
            (f"scenes.{scene_id}.per_recording[{i}].stages", t.stages) for i, t in enumerate(sc.per_recording)
        ]
        for prefix, table in tables:
            bad = [s for s in table if stage_names and s not in stage_names]
            if bad:
                raise ConfigError(
                    f"{named([*prefix.split('.'), bad[0]])}: unknown stage '{prefix}.{bad[0]}'; known stages: {', '.join(stage_names)}"
                )
    touched = []
    stage_texts = []
    for text in overrides:
        parts, _ = parse_override(text)
        parts = with_stage_prefix(parts, stage_names)
        if parts[0] == "stages" and len(parts) > 1:
            stage_texts.append(text)
            if parts[1] not in touched:
                touched.append(parts[1])
    return LoadedConfig(cfg, path, data, touched, stage_texts, set_paths, raw)
