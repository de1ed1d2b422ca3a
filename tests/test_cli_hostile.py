"""The command line where users and scripts push it: closed pipes, narrow and piped tables, missing
recordings under `cache gc`, an interrupted `cache verify`, `init` where it cannot write, and
`--format json` as one valid document on success and an empty stdout on failure."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import cli_env, run_cli


def _one_line(proc: subprocess.CompletedProcess[str], code: int, *needles: str) -> str:
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and "unexpected" not in err and len(err.splitlines()) == 1, proc.stderr
    for n in needles:
        assert n in err, err
    return err


def _manifests(project: Path) -> set[str]:
    return {p.parent.name for p in (project / "artifacts").rglob("manifest.json")}


def test_a_replayed_answer_into_a_closed_pipe_ends_quietly(toy_project: Path) -> None:
    """`hyperdcm-pipe status | head -1`: the answer kept for a rerun is written to a reader that left."""
    script = [sys.executable, "-m", "cli", "status"]  # the console script's path, rerun records included
    env = cli_env(HYPERDCM_DEBUG="")
    first = subprocess.run(script, cwd=toy_project, env=env, capture_output=True, text=True, timeout=120, check=True)
    assert list((Path(env["HYPERDCM_STATE_DIR"]) / "rerun").iterdir())  # the answer was kept: the next call replays it
    read, write = os.pipe()
    os.close(read)  # the reader is gone before a byte is written
    try:
        proc = subprocess.run(script, cwd=toy_project, env=env, stdout=write, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert proc.returncode == 1 and proc.stderr == "", proc.stderr  # as click and rich end the full command
    again = subprocess.run(script, cwd=toy_project, env=env, capture_output=True, text=True, timeout=120, check=True)
    assert again.stdout == first.stdout


def test_gc_removes_nothing_while_a_scene_cannot_be_planned(toy_project: Path) -> None:
    """A recording on a disk that is not mounted must not make its scene's entries look unreachable."""
    run_cli(["run", "toy"], toy_project, check=True)
    built = _manifests(toy_project)
    assert len(built) == 9
    (toy_project / "data" / "a.txt").rename(toy_project / "a.txt.away")
    for args in (["cache", "gc", "--grace", "0", "-y"], ["cache", "gc", "--grace", "0", "--dry-run"]):
        err = _one_line(run_cli(args, toy_project, HYPERDCM_DEBUG=""), 3, "scene A cannot be planned", "data/a.txt", "removes nothing")
        assert "then rerun gc" in err
    assert _manifests(toy_project) == built  # scene A's three entries are all still there
    (toy_project / "a.txt.away").rename(toy_project / "data" / "a.txt")
    ok = run_cli(["cache", "gc", "--grace", "0", "-y"], toy_project, check=True)
    assert "0 entries (0 B) and 0 staging dirs; 9 entries kept" in ok.stdout and _manifests(toy_project) == built
    # --keep-latest counts entries to keep: a negative count would keep all but the oldest
    negative = run_cli(["cache", "gc", "--keep-latest", "-1", "--dry-run"], toy_project)
    assert negative.returncode == 2 and "Invalid value for '--keep-latest'" in negative.stderr and negative.stdout == ""


def test_an_interrupted_verify_still_marks_what_was_built_from_the_damage(toy_project: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C after `cache verify` found a damaged entry: the next verify still marks the entries built from it."""
    from typer.testing import CliRunner

    from cli.app import app
    from pipeline.store import ArtifactStore

    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)["entries"]
    by_stage = {e["stage"]: e for e in ls}
    numbers = by_stage["numbers"]
    part = next(Path(numbers["data"]).glob("*.parquet"))
    part.write_bytes(part.read_bytes()[:-9] + b"damaged!!")  # same size, other bytes: its sha256 no longer matches

    real_verify = ArtifactStore.verify
    seen: list[str] = []

    def verify_then_ctrl_c(self: ArtifactStore, entry):  # type: ignore[no-untyped-def]
        if numbers["key"] in seen:  # the damaged entry was reported: the user presses Ctrl-C on the next one
            raise KeyboardInterrupt
        seen.append(entry.key)
        return real_verify(self, entry)

    monkeypatch.chdir(toy_project)
    monkeypatch.setattr(ArtifactStore, "verify", verify_then_ctrl_c)
    stopped = CliRunner().invoke(app, ["cache", "verify"])
    assert stopped.exit_code != 0 and f"DAMAGED numbers/{numbers['key']}" in stopped.output
    assert len(seen) < len(ls)  # it really stopped before the end
    monkeypatch.setattr(ArtifactStore, "verify", real_verify)

    again = run_cli(["cache", "verify"], toy_project)
    assert again.returncode == 1, (again.stdout, again.stderr)
    assert f"DAMAGED numbers/{numbers['key']}" in again.stdout
    for stage in ("squares", "total"):
        assert f"REBUILD {stage}/{by_stage[stage]['key']}: built from damaged" in again.stdout, again.stdout
    rerun = run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    assert "3 built" in rerun.stdout  # the damaged entry and both built from it, not only the first


LONG = "sübdir with space/rëcording_number_000001_with_a_long_name.txt"


def test_cache_ls_cuts_no_cell_in_a_pipe_or_on_a_narrow_terminal(toy_project: Path) -> None:
    (toy_project / "data" / LONG).parent.mkdir()
    (toy_project / "data" / LONG).write_text("1\n2\n3")
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace('["data/a.txt"]', f'["data/{LONG}"]'))
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    entries = json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)["entries"]
    env = {k: v for k, v in cli_env().items() if k != "COLUMNS"}
    piped = subprocess.run([sys.executable, "-m", "cli.app", "cache", "ls"], cwd=toy_project, env=env, capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0 and "…" not in piped.stdout, piped.stdout
    for e in entries:  # `cache ls | grep NAME` finds each entry's whole row
        (line,) = [ln for ln in piped.stdout.splitlines() if e["key"][:12] in ln]
        assert f"data/{LONG}" in line and e["created"][:19] in line
    narrow = run_cli(["cache", "ls"], toy_project, COLUMNS="60")
    assert narrow.returncode == 0 and "…" not in narrow.stdout  # folded onto more lines, never cut
    assert all(max(len(ln) for ln in out.splitlines()) <= 60 for out in [narrow.stdout])


def test_init_where_it_cannot_write_is_a_config_error(tmp_path: Path) -> None:
    folder = tmp_path / "project"
    folder.mkdir()
    _one_line(run_cli(["--config", str(tmp_path / "nowhere" / "hyperdcm.toml"), "init"], tmp_path, HYPERDCM_DEBUG=""), 2, "nowhere", "does not exist")
    err = _one_line(run_cli(["--config", str(folder), "init", "--force"], tmp_path, HYPERDCM_DEBUG=""), 2, "is a directory")
    assert str(folder / "hyperdcm.toml") in err
    assert "--force" not in _one_line(run_cli(["--config", str(folder), "init"], tmp_path, HYPERDCM_DEBUG=""), 2, "is a directory")
    # /sys is read-only for a container's processes, root included
    proc = run_cli(["--config", "/sys/hyperdcm-test.toml", "init"], tmp_path, HYPERDCM_DEBUG="")
    if proc.returncode == 0:  # pragma: no cover - a machine where /sys is writable
        Path("/sys/hyperdcm-test.toml").unlink()
        pytest.skip("/sys is writable here")
    err = _one_line(proc, 2, "/sys/hyperdcm-test.toml", "cannot write the config")
    assert "--artifacts" not in err and "entries" not in err  # a store's advice does not fit a config file
    assert list(folder.iterdir()) == []


def _strict_json(text: str) -> object:
    """One JSON document as jq reads it: no NaN or Infinity, nothing before or after it."""

    def refuse(name: str) -> None:
        raise AssertionError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_every_json_output_is_one_strict_document_and_a_failure_leaves_stdout_empty(toy_project: Path) -> None:
    run_cli(["run", "toy"], toy_project, check=True)
    key = json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)["entries"][0]["key"]
    commands = [
        ["status", "--format", "json"],
        ["run", "toy", "--dry-run", "--format", "json"],
        ["cache", "ls", "--format", "json"],
        ["cache", "ls", "--current", "--format", "json"],
        ["cache", "show", key],
        ["config", "show", "--format", "json"],
    ]
    for args in [*commands, ["-q", *commands[0]], ["-v", *commands[2]]]:  # -q and -v change stderr only
        doc = _strict_json(run_cli(args, toy_project, check=True).stdout)
        assert isinstance(doc, dict), args
    # a whole command that fails prints no partial or empty document, as `gh --json` and `kubectl -o json`:
    # stdout stays empty, the one-line error goes to stderr, the exit code says which failure
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text() + "\n[scenes.C\n")
    for args in commands:
        proc = run_cli(args, toy_project, HYPERDCM_DEBUG="")
        assert proc.stdout == "", (args, proc.stdout)
        _one_line(proc, 2, "hyperdcm.toml", "not valid TOML")


def test_a_relative_store_is_printed_as_an_absolute_path(toy_project: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """`store`, `path` and `data` name the same folder from any directory, as with the config's [store] path."""
    sub = toy_project / "sub"
    sub.mkdir()
    run_cli(["--artifacts", "elsewhere", "run", "toy", "--scene", "A"], sub, check=True)
    doc = json.loads(run_cli(["--artifacts", "elsewhere", "cache", "ls", "--format", "json"], sub, check=True).stdout)
    assert doc["store"] == str(sub / "elsewhere") and len(doc["entries"]) == 3
    assert all(Path(e["data"]).is_absolute() and Path(e["data"]).is_dir() for e in doc["entries"])
    status = json.loads(run_cli(["status", "--format", "json"], sub, check=True, HYPERDCM_ARTIFACTS="elsewhere").stdout)
    assert status["store"] == str(sub / "elsewhere")
    bare = tmp_path_factory.mktemp("no-project")  # no hyperdcm.toml here or above
    assert json.loads(run_cli(["cache", "ls", "--format", "json"], bare, check=True).stdout)["store"] == str(bare / "artifacts")


def test_names_with_brackets_are_printed_as_they_are(toy_project: Path) -> None:
    """rich reads "[final]" and "[b]" as markup: a table would show "run .txt" and "take.txt", another file's name."""
    names = ["data/run [final].txt", "data/run[b].txt"]
    for i, n in enumerate(names):
        (toy_project / n).write_text(f"1\n{i}")  # other contents: one file under two names would be one recording
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace('["data/a.txt"]', '["data/run*.txt"]'))
    built = run_cli(["-v", "run", "toy", "--scene", "A"], toy_project, check=True)
    # COLUMNS empty as in a user's pipe: pytest's process may export the terminal's width, which folds the cells
    listed = run_cli(["cache", "ls"], toy_project, check=True, COLUMNS="").stdout
    planned = run_cli(["run", "toy", "--scene", "A", "--dry-run"], toy_project, check=True, COLUMNS="").stdout
    for n in names:
        assert f"numbers[A:{n}]" in built.stderr, built.stderr  # the line per built entry, and -v's line per entry to build
        assert built.stderr.count(f"[A:{n}]") == 6
        assert listed.count(n) == 3 and planned.count(n) == 3, (listed, planned)


def test_verify_by_key_takes_an_entry_whose_manifest_is_unreadable(toy_project: Path) -> None:
    """`cache show KEY` says "run `hyperdcm-pipe cache verify` to move it out": `cache verify KEY` must then do it."""
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    by_stage = {e["stage"]: e for e in json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)["entries"]}
    numbers = by_stage["numbers"]
    (Path(numbers["path"]) / "manifest.json").write_text('{"key": 5')
    advice = _one_line(run_cli(["cache", "show", numbers["key"][:8]], toy_project, HYPERDCM_DEBUG=""), 4, "manifest.json is unreadable")
    assert "cache verify" in advice
    proc = run_cli(["cache", "verify", numbers["key"][:8]], toy_project, HYPERDCM_DEBUG="")
    assert proc.returncode == 1 and proc.stderr.strip() == "", (proc.stdout, proc.stderr)
    assert f"DAMAGED numbers/{numbers['key']}: manifest.json is unreadable" in proc.stdout
    for stage in ("squares", "total"):
        assert f"REBUILD {stage}/{by_stage[stage]['key']}" in proc.stdout
    assert not Path(numbers["path"]).exists()  # moved out
    assert "3 built" in run_cli(["run", "toy", "--scene", "A"], toy_project, check=True).stdout


def test_a_relative_config_path_prints_absolute_paths(toy_project: Path) -> None:
    """`-c hyperdcm.toml` (or HYPERDCM_CONFIG=hyperdcm.toml) found the store as `artifacts`, relative, unlike the search."""
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    for args, env in ((["-c", "hyperdcm.toml"], {}), ([], {"HYPERDCM_CONFIG": "hyperdcm.toml"})):
        status = json.loads(run_cli([*args, "status", "--format", "json"], toy_project, check=True, **env).stdout)
        assert status["store"] == str(toy_project / "artifacts"), (args, env)
        doc = json.loads(run_cli([*args, "cache", "ls", "--format", "json"], toy_project, check=True, **env).stdout)
        assert doc["entries"] and all(Path(e["path"]).is_absolute() and Path(e["data"]).is_absolute() for e in doc["entries"])


def test_a_key_that_names_no_single_entry_is_a_usage_error_not_a_store_problem(toy_project: Path) -> None:
    """Exit 4 says the store is damaged; a short, unknown or ambiguous key is the argument's fault (exit 2)."""
    run_cli(["run", "toy"], toy_project, check=True)
    keys = sorted(_manifests(toy_project))
    shared = next((a[:4] for a, b in zip(keys, keys[1:]) if a[:4] == b[:4]), None)
    cases = [(["cache", "show", "f3f"], "too short"), (["cache", "show", "zzzz"], "no committed entry"), (["cache", "verify", "zzzz"], "no committed entry")]
    if shared:  # two of this run's keys happen to share 4 digits
        cases.append((["cache", "show", shared], "is ambiguous"))
    for args, needle in cases:
        _one_line(run_cli(args, toy_project), 2, needle)
    assert json.loads(run_cli(["cache", "show", keys[0][:8]], toy_project, check=True).stdout)["key"] == keys[0]


def test_a_listing_into_a_pipe_is_one_aligned_line_per_row_with_every_cell_whole() -> None:
    from cli.render import aligned_columns

    text = aligned_columns(["stage", "recording", "rows"], [["caption", "data/a b/rec_1.mcap", "7"], ["visfeat", "x", "12345"]], right=frozenset({2}))
    assert text.splitlines() == [
        "stage    recording             rows",
        "caption  data/a b/rec_1.mcap      7",
        "visfeat  x                    12345",
    ]
