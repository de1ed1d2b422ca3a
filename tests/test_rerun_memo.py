"""A repeated fully cached `run` (and `status`) is answered from its record without loading typer or the config
models, and every change to what it read sends it back to the full command, which answers the new question."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.plan_reads import recording, saw_file, saw_glob, saw_listing, unchanged
from tests.conftest import REPO, TOY_CONFIG, cli_env, toy_project  # noqa: F401  (fixture)

HEAVY = ("typer", "pydantic", "pyarrow", "rich")


def _cli(cwd: Path, *args: str, **env: str) -> tuple[subprocess.CompletedProcess[str], set[str]]:
    """Run the console script's module under -X importtime: (the process with import lines removed, modules imported)."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cli", *args], cwd=cwd, env=cli_env(**env), capture_output=True, text=True
    )
    modules, rest = set(), []
    for line in proc.stderr.splitlines(keepends=True):
        if line.startswith("import time:"):
            modules.add(line.rsplit("|", 1)[1].strip().split(".")[0])
        else:
            rest.append(line)
    proc.stderr = "".join(rest)
    assert proc.returncode == 0, proc.stderr
    return proc, modules


def one_module_project(root: Path, monkeypatch: pytest.MonkeyPatch, text: str) -> Path:
    """A project of one package holding one module of ``text``, as the code fingerprint sees it; the module."""
    import pipeline.rerun_memo as memo

    (root / "pkg").mkdir()
    (root / "pkg" / "__init__.py").write_text("")
    mod = root / "pkg" / "stage.py"
    mod.write_text(text)
    monkeypatch.setattr(memo, "_PROJECT_ROOT", root)
    return mod


def _replayed(modules: set[str]) -> bool:
    return not any(m in modules for m in HEAVY)


def _plugin_project(root: Path) -> Path:
    """The toy project with its stages in a plugin package of its own (so a test may edit the plugin's source)."""
    pkg = root / "plug" / "toyplug"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "stages.py").write_text((REPO / "tests" / "toy_stages.py").read_text().replace('"tests.toy_stages:', '"toyplug.stages:'))
    (root / "hyperdcm.toml").write_text(
        TOY_CONFIG.replace('plugins = ["tests.toy_stages"]', 'plugins = ["toyplug.stages"]').replace(
            'recordings = ["data/b1.txt", "data/b2.txt"]', 'recordings = ["data/b*.txt"]'
        )
    )
    return root


@pytest.fixture
def project(toy_project: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    env = {
        "HYPERDCM_STATE_DIR": str(tmp_path_factory.mktemp("state")),
        "PYTHONPATH": f"{REPO}{os.pathsep}{toy_project / 'plug'}",
    }
    return _plugin_project(toy_project), env


def _cached_twice(cwd: Path, env: dict[str, str], *args: str) -> str:
    """Build, then run once more fully cached (this writes the record); the cached answer."""
    _cli(cwd, *args, **env)
    proc, modules = _cli(cwd, *args, **env)
    assert not _replayed(modules), "the first cached run plans in full"
    return proc.stdout


def test_a_repeated_cached_run_is_answered_without_typer_or_the_config_models(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    answer = _cached_twice(cwd, env, "-q", "run", "total")
    assert answer.startswith("0 built, 0 reused from another process, ")
    proc, modules = _cli(cwd, "-q", "run", "total", **env)
    assert _replayed(modules), sorted(m for m in modules if m in HEAVY)
    assert proc.stdout == answer
    other, modules = _cli(cwd, "-q", "run", "total", "--scene", "A", **env)  # another question: its own record
    assert not _replayed(modules) and other.stdout != answer


def test_scene_warnings_are_replayed_on_stderr(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    with open(cwd / "plug" / "toyplug" / "stages.py", "a") as f:  # a stage whose scenes always need attention
        f.write('\nNumbersStage.scene_summary = classmethod(lambda cls, reports: f"{len(reports)} recordings looked at")\n')
    _cached_twice(cwd, env, "-q", "run", "total")
    slow, _ = _cli(cwd, "-q", "run", "total", **{**env, "HYPERDCM_NO_RERUN_MEMO": "1"})
    fast, modules = _cli(cwd, "-q", "run", "total", **env)
    assert _replayed(modules)
    assert "WARNING scene B: numbers: 2 recordings looked at" in fast.stderr and fast.stderr == slow.stderr


def _edit_config(cwd: Path) -> None:
    p = cwd / "hyperdcm.toml"
    p.write_text(p.read_text().replace("offset = 1", "offset = 2"))


def _edit_recording(cwd: Path) -> None:
    (cwd / "data" / "a.txt").write_text("\n".join(str(i) for i in range(50)))


def _new_recording(cwd: Path) -> None:
    (cwd / "data" / "b3.txt").write_text("1\n2\n3")


def _drop_entries(cwd: Path) -> None:
    shutil.rmtree(cwd / "artifacts")


def _edit_plugin(cwd: Path) -> None:
    src = cwd / "plug" / "toyplug" / "stages.py"
    src.write_text(src.read_text().replace('version = "1"', 'version = "2"', 1))


@pytest.mark.parametrize("change", [_edit_config, _edit_recording, _new_recording, _drop_entries, _edit_plugin])
def test_any_change_to_what_the_run_read_is_answered_by_the_full_command(project: tuple[Path, dict[str, str]], change) -> None:  # type: ignore[no-untyped-def]
    cwd, env = project
    before = _cached_twice(cwd, env, "-q", "run", "total")
    time.sleep(0.01)  # a new mtime even on coarse clocks
    change(cwd)
    proc, modules = _cli(cwd, "-q", "run", "total", **env)
    assert not _replayed(modules)
    built = int(proc.stdout.split(" built")[0])
    assert built > 0 and proc.stdout != before
    again, modules = _cli(cwd, "-q", "run", "total", **env)  # cached again: planned in full once more, recorded
    assert not _replayed(modules) and again.stdout.startswith("0 built")
    third, modules = _cli(cwd, "-q", "run", "total", **env)
    assert _replayed(modules) and third.stdout == again.stdout


def test_status_is_replayed_until_the_store_changes(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    first, _ = _cli(cwd, "status", "--format", "json", **env)
    second, modules = _cli(cwd, "status", "--format", "json", **env)
    assert _replayed(modules) and second.stdout == first.stdout
    assert {c["built"] for c in json.loads(first.stdout)["cells"]} == {0}
    _cli(cwd, "-q", "run", "numbers", "--scene", "A", **env)
    after, modules = _cli(cwd, "status", "--format", "json", **env)
    assert not _replayed(modules)
    cells = {(c["stage"], c["scene"]): c["built"] for c in json.loads(after.stdout)["cells"]}
    assert cells[("numbers", "A")] == 1 and cells[("numbers", "B")] == 0


def test_switched_off_it_neither_records_nor_replays(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    env = {**env, "HYPERDCM_NO_RERUN_MEMO": "1"}
    _cached_twice(cwd, env, "-q", "run", "total")
    _, modules = _cli(cwd, "-q", "run", "total", **env)
    assert not _replayed(modules)
    assert not list(Path(env["HYPERDCM_STATE_DIR"]).rglob("rerun/*/*.json"))


def test_plan_reads_notice_changed_added_and_removed_files(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    a, gone = tmp_path / "d" / "a.txt", tmp_path / "absent.txt"
    a.write_text("1")
    with recording() as reads:
        saw_file(a)
        saw_file(gone)
        saw_glob(str(tmp_path / "d" / "*.txt"), [str(a)])
        saw_listing(tmp_path / "d")
    saw_file(tmp_path / "outside.txt")  # after the block: not recorded
    assert unchanged(reads) and str(tmp_path / "outside.txt") not in reads.files
    time.sleep(0.01)
    a.write_text("2")
    assert not unchanged(reads)
    with recording() as reads:
        saw_file(gone)
        saw_glob(str(tmp_path / "d" / "*.txt"), [str(a)])
    (tmp_path / "d" / "b.txt").write_text("")  # a new match of the glob
    assert not unchanged(reads)
    with recording() as reads:
        saw_file(gone)
    gone.write_text("")  # a file that was missing appears
    assert not unchanged(reads)


def test_the_code_fingerprint_follows_the_sources(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pipeline.rerun_memo as memo

    mod = one_module_project(tmp_path, monkeypatch, "VERSION = 1\n")
    before = memo.code_fingerprint()
    assert memo.code_fingerprint() == before
    mod.write_text("VERSION = 2\n")
    assert memo.code_fingerprint() != before
