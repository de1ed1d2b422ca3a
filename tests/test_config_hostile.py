"""Odd project configs and --set overrides: one-line errors naming the field, never an override that is silently dropped."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from pipeline.config import load_config, parse_override
from pipeline.errors import ConfigError
from tests.conftest import TOY_CONFIG, run_cli


def _one_line_error(proc, *needles: str, code: int = 2) -> None:  # type: ignore[no-untyped-def]
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and len(err.splitlines()) == 1, proc.stderr
    for n in needles:
        assert n in err, err


@pytest.mark.parametrize("plugins", ['"tests.toy_stages"', "[1]", '[""]', '[".relative"]', '["a..b"]'])
def test_plugins_that_are_no_list_of_module_names_are_a_config_error(toy_project: Path, plugins: str) -> None:
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(TOY_CONFIG.replace('plugins = ["tests.toy_stages"]', f"plugins = {plugins}"))
    for args in (["status"], ["run", "toy"], ["cache", "ls"]):
        _one_line_error(run_cli(args, toy_project), "hyperdcm.toml", "project.plugins", "list of module names")


def test_a_project_that_is_not_a_table_is_a_config_error(toy_project: Path) -> None:
    (toy_project / "hyperdcm.toml").write_text('project = 5\n[scenes.A]\nrecordings = ["data/a.txt"]\n')
    _one_line_error(run_cli(["status"], toy_project), "'project'", "valid dictionary")


def test_arrays_nested_too_deep_are_a_config_error(tmp_path: Path) -> None:
    cfg = tmp_path / "hyperdcm.toml"
    cfg.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nested too deep"):
        load_config(cfg)


@pytest.mark.parametrize("text", [".x=1", "squares..offset=2", "squares.offset.=2", "squares. .offset=2"])
def test_an_override_key_with_an_empty_part_is_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="empty part"):
        parse_override(text)


def test_an_override_of_a_stage_the_command_does_not_plan_is_still_validated(toy_project: Path) -> None:
    # `run toy` never plans decode or chunked: their overrides were accepted and dropped
    _one_line_error(run_cli(["run", "toy", "--set", "chunked.shard_rows=lots"], toy_project), "stages.chunked.shard_rows")
    _one_line_error(run_cli(["run", "toy", "-n", "--set", "decode.nosuch=1"], toy_project), "stages.decode.nosuch", "unknown key")
    ok = run_cli(["run", "toy", "-n", "--format", "json", "--set", "chunked.shard_rows=5"], toy_project, check=True)
    assert json.loads(ok.stdout)["misses"] > 0


def test_a_bad_setting_in_a_scene_or_recording_table_names_that_table(toy_project: Path) -> None:
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(TOY_CONFIG + '\n[scenes.A.stages.numbers]\nscael = 2\n')
    _one_line_error(run_cli(["run", "toy", "-n"], toy_project), "unknown key 'scenes.A.stages.numbers.scael'")
    cfg.write_text(TOY_CONFIG + '\n[[scenes.B.per_recording]]\nmatch = "b2.txt"\nstages = {numbers = {scale = "x"}}\n')
    _one_line_error(run_cli(["run", "toy", "-n"], toy_project), "'scenes.B.per_recording[0].stages.numbers.scale'")


def test_format_typos_are_refused_not_answered_with_a_table(toy_project: Path) -> None:
    for args, option in (
        (["cache", "ls", "--format", "jsno"], "--format"),
        (["config", "show", "--format", "yaml"], "--format"),
        (["cache", "ls", "--paths", "--format", "json"], "--paths"),
        # checked before the run is looked for: no such run here, and still the option is what is named
        (["memory", "show", "no-such-run", "--format", "yaml"], "--format"),
        (["eval", "online", "--policy", "still", "--format", "yaml"], "--format"),
        (["export", "--scene", "A", "--format", "csv", "--out", "x"], "--format"),
    ):
        proc = run_cli(args, toy_project)
        assert proc.returncode == 2 and proc.stdout == "" and option in proc.stderr, proc


def test_a_store_of_a_newer_version_is_refused_by_read_only_commands(toy_project: Path) -> None:
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    before = {p: p.read_bytes() for p in (toy_project / "artifacts").rglob("manifest.json")}
    assert before
    (toy_project / "artifacts" / "STORE.json").write_text(json.dumps({"layout": 99}))
    for args in (["status"], ["cache", "ls", "--format", "json"], ["cache", "verify"], ["cache", "gc", "--grace", "0", "-y"], ["run", "toy"]):
        _one_line_error(run_cli(args, toy_project), "store layout 99", code=4)
    after = {p: p.read_bytes() for p in (toy_project / "artifacts").rglob("manifest.json")}
    assert after == before  # gc and verify removed, moved and rewrote nothing


def test_a_config_saved_with_a_byte_order_mark_reads_as_without(toy_project: Path) -> None:
    # what Notepad writes as "UTF-8": the same settings, three bytes in front
    cfg = toy_project / "hyperdcm.toml"
    plain = load_config(cfg)
    cfg.write_bytes(b"\xef\xbb\xbf" + cfg.read_bytes().replace(b"\n", b"\r\n"))
    marked = load_config(cfg)
    assert marked.scene_ids() == plain.scene_ids() and marked.raw == plain.raw
    assert run_cli(["--config", str(cfg), "run", "toy", "--scene", "A", "--dry-run"], toy_project).returncode == 0


def test_a_recording_named_with_brackets_is_that_file_not_a_pattern(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "run [final].mcap").write_bytes(b"x")
    (tmp_path / "data" / "other.mcap").write_bytes(b"y")
    cfg = tmp_path / "hyperdcm.toml"
    cfg.write_text('[scenes.A]\nrecordings = ["data/run [final].mcap"]\n[scenes.B]\nrecordings = ["data/[o]ther.mcap"]\n')
    loaded = load_config(cfg)
    assert loaded.recordings("A") == [("data/run [final].mcap", tmp_path / "data" / "run [final].mcap")]
    assert [label for label, _ in loaded.recordings("B")] == ["data/other.mcap"]  # a pattern still globs


def test_set_reaches_the_project_table_and_the_project_stage_alike(toy_project: Path) -> None:
    """`--set project.name=x` was rewritten to the stage named "project" (`unknown key stages.project.name`)."""
    from pipeline.config import with_stage_prefix

    stages = ["decode", "project"]
    assert with_stage_prefix(["project", "name"], stages) == ["project", "name"]
    assert with_stage_prefix(["project", "plugins"], stages) == ["project", "plugins"]
    assert with_stage_prefix(["project", "scale"], stages) == ["stages", "project", "scale"]  # the stage's own field
    assert with_stage_prefix(["decode", "rate_hz"], stages) == ["stages", "decode", "rate_hz"]
    assert with_stage_prefix(["store", "path"], stages) == ["store", "path"]
    shown = run_cli(["config", "show", "--set", "project.name=renamed"], toy_project)
    assert shown.returncode == 0 and "renamed" in shown.stdout, shown.stderr


def test_export_of_no_scene_or_one_scene_twice_says_so(toy_project: Path) -> None:
    empty = run_cli(["export", "--scene", "", "--out", "x"], toy_project)
    assert empty.returncode == 2 and "names no scene; pass one scene id (declared: A, B)" in empty.stderr, empty.stderr
    twice = run_cli(["export", "--scene", "A,A", "--out", "x"], toy_project)
    assert "one scene at a time" not in twice.stderr, twice.stderr  # A,A is scene A


# ---- hostile paths and config files --------------------------------------------------------------
def _scene_config(tmp_path: Path, recordings: str) -> Path:
    cfg = tmp_path / "hyperdcm.toml"
    cfg.write_text(f'[project]\nname = "p"\n\n[scenes.A]\nrecordings = [{recordings}]\n')
    return cfg


def test_a_nul_in_a_recordings_path_is_a_config_error_naming_the_field(tmp_path: Path) -> None:
    cfg = load_config(_scene_config(tmp_path, '"data/\\u0000x.mcap"'))
    with pytest.raises(ConfigError, match=r"scenes\.A\.recordings: 'data/\\x00x\.mcap' contains a NUL character"):
        cfg.recordings("A")


def test_a_path_component_too_long_for_the_file_system_is_a_config_error(tmp_path: Path) -> None:
    long = "a" * 300  # NAME_MAX is 255 on the usual Linux file systems
    (tmp_path / "data").mkdir()  # the long name is then the first component looked up that fails
    cfg = load_config(_scene_config(tmp_path, f'"data/{long}/*.mcap"'))
    with pytest.raises(ConfigError, match=r"scenes\.A\.recordings: 'data/a+/\*\.mcap' cannot be looked up \(File name too long\)"):
        cfg.recordings("A")


@pytest.mark.parametrize(("name", "error"), [("a" * 300 + ".mcap", "File name too long"), ("loop/x.mcap", "Too many levels of symbolic links")])
def test_a_recording_named_without_a_pattern_that_cannot_be_looked_up_is_a_config_error(tmp_path: Path, name: str, error: str) -> None:
    """Not only a pattern: a plain file name too long, or under a loop of links, was planned and failed in
    decode as "cannot read the recording" (exit 3, advising read access), never naming the field."""
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "loop").symlink_to("loop")
    cfg = load_config(_scene_config(tmp_path, f'"data/{name}"'))
    with pytest.raises(ConfigError, match=rf"scenes\.A\.recordings: 'data/[^']+' cannot be looked up \({error}\); fix the path"):
        cfg.recordings("A")


def test_a_loop_of_links_in_a_pattern_matches_nothing_and_is_not_a_crash(tmp_path: Path) -> None:
    from pipeline.plan_reads import file_identity, recording, unchanged

    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "loop").symlink_to("loop")
    cfg = load_config(_scene_config(tmp_path, '"data/loop/*.mcap"'))
    with recording() as reads:  # the planner records what it looked at, the loop included
        with pytest.raises(ConfigError, match="pattern 'data/loop/\\*.mcap' matches no file"):
            cfg.recordings("A")
    assert file_identity(tmp_path / "data" / "loop" / "x") is None and unchanged(reads)


def test_a_config_given_as_a_device_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="/dev/null: a device, not a config file"):
        load_config(Path("/dev/null"))  # it reads as an empty config: no scenes, no store, no error


def test_a_config_given_as_a_socket_is_refused_as_a_socket(tmp_path: Path) -> None:
    import socket

    path = tmp_path / "hyperdcm.toml"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        try:
            server.bind(str(path))
        except OSError as exc:  # a socket path is limited to about 100 bytes (macOS's temporary folders are long)
            pytest.skip(f"cannot bind a socket at {path}: {exc}")
        with pytest.raises(ConfigError, match="hyperdcm.toml: a socket, not a config file"):
            load_config(path)
    finally:
        server.close()


def test_a_named_pipe_without_a_writer_is_an_error_not_a_hang(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import threading

    import pipeline.config as config_module

    monkeypatch.setattr(config_module, "PIPE_WAIT_S", 0.3)
    fifo = tmp_path / "hyperdcm.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="a named pipe that no process wrote to in 0 s"):
        load_config(fifo)

    # with a writer it reads, and a second read in the same process gets the same text, not a wait
    text = '[project]\nname = "piped"\n\n[scenes.A]\nrecordings = ["data/a.mcap"]\n'
    writer = threading.Thread(target=lambda: fifo.write_text(text))
    writer.start()
    try:
        first = load_config(fifo)
    finally:
        writer.join(5)
    again = load_config(fifo)
    assert first.config.project.name == again.config.project.name == "piped"
    assert first.base_dir == tmp_path  # a named pipe in a project folder is that folder's config


def test_a_named_pipe_whose_writer_starts_later_is_waited_for_where_select_says_end_of_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """POSIX lets select() call a FIFO with no writer yet readable, and read() then gives end of file (macOS does
    both); only Linux waits for the writer there. The config read was then empty: no scenes, no error."""
    import os
    import select
    import threading
    import time

    monkeypatch.setattr(select, "select", lambda r, w, x, *timeout: (list(r), [], []))  # what POSIX allows
    fifo = tmp_path / "hyperdcm.toml"
    os.mkfifo(fifo)
    text = '[project]\nname = "late"\n\n[scenes.A]\nrecordings = ["data/a.mcap"]\n'

    def write() -> None:
        time.sleep(0.3)  # the writer starts after the command
        fifo.write_text(text)

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    try:
        cfg = load_config(fifo)
    finally:
        writer.join(5)
        if writer.is_alive():  # no reader took its text: let its open return
            os.close(os.open(fifo, os.O_RDONLY | os.O_NONBLOCK))
    assert cfg.config.project.name == "late" and list(cfg.config.scenes) == ["A"]


def test_a_process_substitution_config_finds_paths_from_the_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.config import LoadedConfig, ProjectConfig

    monkeypatch.chdir(tmp_path)
    for fd_path in ("/dev/fd/63", "/proc/self/fd/63", "/proc/4242/fd/10"):
        assert LoadedConfig(ProjectConfig(), Path(fd_path), {}).base_dir == tmp_path, fd_path
    assert LoadedConfig(ProjectConfig(), tmp_path / "sub" / "hyperdcm.toml", {}).base_dir == tmp_path / "sub"


@pytest.mark.parametrize(
    ("body", "needle"),
    [("{a = {when = 1979-05-27}}", "a.when is a date"), ("{t = [1, 07:32:00]}", "t[1] is a time"), ("{x = nan}", "x is nan")],
)
def test_extra_body_fields_json_cannot_carry_are_refused_at_load(body: str, needle: str) -> None:
    from pydantic import ValidationError

    from stages.llm_client.openai_settings import OpenAIEndpointConfig

    import tomllib

    value = tomllib.loads(f"v = {body}")["v"]
    with pytest.raises(ValidationError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        OpenAIEndpointConfig(model="m", extra_body=value)
    ok = OpenAIEndpointConfig(model="m", extra_body={"chat_template_kwargs": {"enable_thinking": False}, "stop": ["\n"], "seed": 1})
    assert ok.extra_body["chat_template_kwargs"] == {"enable_thinking": False}


def test_a_bad_value_from_set_names_the_set_not_the_file(toy_project: Path) -> None:
    proc = run_cli(["run", "toy", "-n", "--set", "chunked.shard_rows=lots"], toy_project)
    _one_line_error(proc, "--set 'chunked.shard_rows=lots'", "stages.chunked.shard_rows")
    assert "hyperdcm.toml" not in proc.stderr
    proc = run_cli(["status", "--set", "store.lock=x"], toy_project)
    _one_line_error(proc, "--set 'store.lock=x'", "'store.lock'")
    # a value from the file still names the file, with a --set of another field beside it
    (toy_project / "hyperdcm.toml").write_text(TOY_CONFIG + '\n[scenes.A.stages.numbers]\nscael = 2\n')
    _one_line_error(run_cli(["run", "toy", "-n", "--set", "chunked.shard_rows=5"], toy_project), "hyperdcm.toml", "scenes.A.stages.numbers.scael")


def test_a_check_of_two_fields_names_the_file_and_the_set_when_each_gave_one(tmp_path: Path) -> None:
    """decode's check of max_frame_gap_s against rate_hz: the file gave one, a valid --set the other. Naming the
    --set alone told the user their option was wrong; it is the pair."""
    (tmp_path / "a.mcap").write_bytes(b"")
    cfg = _scene_config(tmp_path, '"a.mcap"')
    cfg.write_text(cfg.read_text() + "\n[stages.decode]\nmax_frame_gap_s = 0.2\n")
    proc = run_cli(["status", "--set", "decode.rate_hz=4"], tmp_path)
    _one_line_error(proc, f"{cfg} and --set 'decode.rate_hz=4': 'stages.decode'", "max_frame_gap_s=0.2")
    # the --set replaced the only value the file gave under the table: the --set alone
    proc = run_cli(["status", "--set", "decode.max_frame_gap_s=0.1"], tmp_path)
    _one_line_error(proc, "--set 'decode.max_frame_gap_s=0.1': 'stages.decode'")
    assert "hyperdcm.toml" not in proc.stderr


@pytest.mark.parametrize(
    "text", ["stages.nosuch.x=1", "executor.ray.stages.nosuch.batch_size=4", "scenes.A.stages.nosuch.x=1"]
)
def test_an_unknown_stage_from_set_names_the_set_not_the_file(tmp_path: Path, text: str) -> None:
    """The file does not hold it: naming the file sent the user looking for a table that is not there."""
    with pytest.raises(ConfigError, match=rf"^--set '{re.escape(text)}': unknown stage '[^']*nosuch\]?'") as info:
        load_config(_scene_config(tmp_path, '"data/a.mcap"'), [text], stage_names=["decode", "squares"])
    assert "hyperdcm.toml" not in str(info.value)


def test_a_typo_in_a_ray_stage_table_is_an_error_with_the_local_executor_too(toy_project: Path) -> None:
    (toy_project / "hyperdcm.toml").write_text(TOY_CONFIG + "\n[executor.ray.stages.numbrs]\nbatch_size = 4\n")
    for args in (["status"], ["run", "toy", "-n"]):
        _one_line_error(run_cli(args, toy_project), "hyperdcm.toml", "unknown stage '[executor.ray.stages.numbrs]'", "known stages: ")


def test_a_nul_in_the_store_path_is_refused_not_listed_as_an_empty_store(toy_project: Path) -> None:
    (toy_project / "hyperdcm.toml").write_text(TOY_CONFIG.replace("[project]", '[store]\npath = "art\\u0000x"\n\n[project]', 1))
    for args in (["cache", "ls"], ["status"]):
        _one_line_error(run_cli(args, toy_project), "'store.path'", "contains a NUL character")


@pytest.mark.parametrize("args", [["status"], ["cache", "ls"], ["sim", "generate", "--scenes", "A", "--out", "{long}"], ["report", "{long}"]])
def test_a_path_with_a_component_too_long_is_a_one_line_error_from_every_command(toy_project: Path, args: list[str]) -> None:
    long = str(toy_project / ("a" * 300))
    full = ["--artifacts", long, *args] if "{long}" not in args else [a.replace("{long}", long) for a in args]
    _one_line_error(run_cli(full, toy_project), "File name too long", "shorten the path")


def test_path_failures_are_config_errors_and_other_failures_are_not() -> None:
    import errno

    from pipeline.errors import path_failure

    loop = path_failure(OSError(errno.ELOOP, "Too many levels of symbolic links", "/data/loop/x.mcap"))
    assert isinstance(loop, ConfigError) and str(loop).startswith("/data/loop/x.mcap: Too many levels of symbolic links; a symbolic link")
    assert "NUL character" in str(path_failure(ValueError("embedded null byte")))
    assert path_failure(OSError(errno.EIO, "Input/output error")) is None
    assert path_failure(ValueError("something else")) is None and path_failure(KeyError("x")) is None
