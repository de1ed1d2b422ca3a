"""A replayed answer is never stale: each way the record could miss a change (code it did not fingerprint,
an output drawn for another encoding, a file edited within one clock tick of its stat, a module edited
while the command ran) sends the next call to the full command, which gives the answer of today."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

import pipeline.rerun_memo as memo
from pipeline.plan_reads import recording, saw_file, unchanged
from tests.conftest import toy_project  # noqa: F401  (fixture)
from tests.test_rerun_memo import _cli, _plugin_project, _replayed, one_module_project, project  # noqa: F401  (fixture)


def _built(stdout: str) -> int:
    return int(stdout.split(" built")[0])


def _entries(stdout: str) -> int:
    """Every entry a `run` summary counts: built, reused and cached."""
    head = stdout.split(";")[0]
    return sum(int(part.split()[0]) for part in head.split(", "))


def _state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    state = tmp_path / "state"
    monkeypatch.setenv("HYPERDCM_STATE_DIR", str(state))
    monkeypatch.delenv(memo.DISABLE_ENV, raising=False)
    return state


# ---- what the output was drawn for ------------------------------------------------------------


def test_a_record_drawn_for_utf8_is_not_replayed_into_an_ascii_stdout(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    _cli(cwd, "status", **env)
    utf8, modules = _cli(cwd, "status", **env)
    assert _replayed(modules) and "━" in utf8.stdout  # the table's rules, as a UTF-8 terminal draws them
    ascii_env = {**env, "PYTHONIOENCODING": "ascii"}
    truth, _ = _cli(cwd, "status", **{**ascii_env, memo.DISABLE_ENV: "1"})
    answer, _ = _cli(cwd, "status", **ascii_env)  # _cli asserts exit 0: no UnicodeEncodeError
    assert answer.stdout == truth.stdout and answer.stdout.isascii()


# ---- code the stages are made of ----------------------------------------------------------------


def _plugin_with_helper(cwd: Path) -> Path:
    """The plugin takes its stage's version from a module of its own beside the package; that module's path."""
    helper = cwd / "plug" / "toyhelp.py"
    helper.write_text('NUMBERS_VERSION = "1"\n')
    stages = cwd / "plug" / "toyplug" / "stages.py"
    stages.write_text(stages.read_text().replace('version = "1"', 'version = __import__("toyhelp").NUMBERS_VERSION', 1))
    return helper


def test_an_edited_module_that_a_plugin_imports_is_planned_in_full(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    helper = _plugin_with_helper(cwd)
    _cli(cwd, "-q", "run", "total", **env)
    cached, _ = _cli(cwd, "-q", "run", "total", **env)
    _, modules = _cli(cwd, "-q", "run", "total", **env)
    assert _replayed(modules)
    helper.write_text('NUMBERS_VERSION = "2"\n')  # numbers' key moves, and with it every entry below
    after, modules = _cli(cwd, "-q", "run", "total", **env)
    assert not _replayed(modules)
    assert _built(after.stdout) == _entries(cached.stdout) > 0


def test_an_edited_plugin_in_a_namespace_package_is_planned_in_full(project: tuple[Path, dict[str, str]]) -> None:
    cwd, env = project
    (cwd / "plug" / "toyplug" / "__init__.py").unlink()  # a folder on the path without __init__.py
    _cli(cwd, "-q", "run", "total", **env)
    _cli(cwd, "-q", "run", "total", **env)
    _, modules = _cli(cwd, "-q", "run", "total", **env)
    assert _replayed(modules)
    src = cwd / "plug" / "toyplug" / "stages.py"
    src.write_text(src.read_text().replace('version = "1"', 'version = "2"', 1))
    after, modules = _cli(cwd, "-q", "run", "total", **env)
    assert not _replayed(modules) and _built(after.stdout) > 0


def test_the_code_fingerprint_sees_an_in_place_edit_whose_mtime_was_set_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mod = one_module_project(tmp_path, monkeypatch, 'version = "1"\n')
    before_st = mod.stat()
    before = memo.code_fingerprint()
    time.sleep(0.01)
    mod.write_text('version = "2"\n')  # same size
    os.utime(mod, ns=(before_st.st_atime_ns, before_st.st_mtime_ns))  # rsync --times, touch -r
    assert mod.stat().st_size == before_st.st_size and mod.stat().st_mtime_ns == before_st.st_mtime_ns
    assert memo.code_fingerprint() != before


def test_a_dangling_source_link_neither_breaks_the_command_nor_replays(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Emacs marks a modified buffer with a dangling link ``.#stage.py`` beside the file."""
    state = _state(tmp_path, monkeypatch)
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "stage.py").write_text("X = 1\n")
    (tmp_path / "pkg" / ".#stage.py").symlink_to("someone@host.1234:1700000000")
    monkeypatch.setattr(memo, "_PROJECT_ROOT", tmp_path)
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    argv = ["-q", "run", "dangling-link-test"]
    assert memo.replay(argv) is False  # no record yet
    with recording() as reads:
        pass
    memo.remember(argv, reads, "0 built\n")  # the answer was printed: keeping it must not fail the command
    assert list(state.rglob("rerun/*/*.json"))
    assert memo.replay(argv) is True


# ---- files changed where a stat cannot see it -----------------------------------------------------


def test_a_same_size_rewrite_within_the_clock_tick_of_the_stat_is_not_replayed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A file's times move in clock ticks: a second on ext3, HFS+, FAT and many NFS servers (Linux's
    multigrain timestamps make local ext4 and xfs exact). Rewritten within the tick it was looked at,
    with its size kept, a file keeps its whole identity; such a filesystem is simulated here."""
    state = _state(tmp_path, monkeypatch)
    real_stat = os.stat

    def whole_seconds(path: str | os.PathLike[str], *args: object, **kwargs: object) -> os.stat_result:
        st = real_stat(path, *args, **kwargs)  # type: ignore[arg-type]
        fields = {n: getattr(st, n) for n in dir(st) if n.startswith("st_")}
        fields.update({n: fields[n] // 10**9 * 10**9 for n in ("st_mtime_ns", "st_ctime_ns")})
        return os.stat_result(tuple(st), fields)

    f = tmp_path / "rate.toml"
    argv = ["status", "same-tick-test"]
    while time.time_ns() % 10**9 > 3 * 10**8:  # the command's start and both writes in one second
        time.sleep(0.02)
    f.write_text("rate_hz = 1\n")
    with monkeypatch.context() as coarse:  # undone before pytest itself stats files for its report
        coarse.setattr(os, "stat", whole_seconds)
        coarse.setattr(memo, "_code_at_start", None, raising=False)
        memo.replay(argv)  # the command starts
        with recording() as reads:
            saw_file(f)  # planning looks at the config, then reads it
        memo.remember(argv, reads, "rate 1\n")
        f.write_text("rate_hz = 2\n")  # a script's next step, in the same second
        st = os.stat(f)
        same_identity = [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns] == reads.files[str(f)][:5]
        replayed = memo.replay(argv)
    if not same_identity:
        pytest.skip("the second write fell in the next second after all (a loaded machine)")
    assert list(state.rglob("rerun/*/*.json")), "the answer was kept"
    assert replayed is False


def test_a_module_edited_while_the_command_ran_is_not_vouched_for(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The plugin was imported, then saved in the editor before the answer was kept: the answer is the old code's."""
    _state(tmp_path, monkeypatch)
    name = "soundness_edited_plugin"
    (tmp_path / "src").mkdir()  # beside the state folder, whose growth would change a sys.path entry's listing
    mod = tmp_path / "src" / f"{name}.py"
    mod.write_text('version = "1"\n')
    monkeypatch.syspath_prepend(str(tmp_path / "src"))
    time.sleep(0.1)  # saved well before the command started
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    argv = ["status", "edited-while-running-test"]
    try:
        assert memo.replay(argv) is False  # the command starts: no record yet
        __import__(name)  # planning loads the plugin
        time.sleep(0.1)
        mod.write_text('version = "2"\n')  # saved in the editor while the command plans
        with recording() as reads:
            pass
        memo.remember(argv, reads, "9 cached\n")
        assert memo.replay(argv) is False
    finally:
        sys.modules.pop(name, None)


def test_records_written_at_once_by_two_writers_stay_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two machines sharing a home folder can run processes with one pid: each writer has a temporary file of its own."""
    state = _state(tmp_path, monkeypatch)
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    argv = ["status", "two-writers-test"]
    memo.replay(argv)
    written: list[str] = []
    real_replace = os.replace

    def watch(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
        written.append(os.fspath(src))
        real_replace(src, dst)

    monkeypatch.setattr(memo.os, "replace", watch)
    with recording() as reads:
        pass
    memo.remember(argv, reads, "a\n")
    memo.remember(argv, reads, "b\n")
    assert len(set(written)) == 2
    (record,) = state.rglob("rerun/*/*.json")
    assert json.loads(record.read_text())["stdout"] == "b\n"


def test_a_file_that_arrives_in_a_recording_folder_while_it_is_hashed_is_not_vouched_for(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A camera still writing into a NoMaD folder: a frame saved after the walk but before the folder is
    listed is in the recorded listing, not in the digest; a replay would give the digest without it."""
    from pipeline import filehash

    state = _state(tmp_path, monkeypatch)
    folder = tmp_path / "traj0"
    folder.mkdir()
    for i in range(3):
        (folder / f"{i}.jpg").write_bytes(bytes([i]) * 10)
    real_walk = filehash.tree_files

    def walk_then_a_frame_arrives(root: Path) -> tuple[list[Path], list[Path]]:
        found = real_walk(root)
        (root / "3.jpg").write_bytes(b"\x03" * 10)
        return found

    time.sleep(0.05)  # the folder was written before the command started
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    argv = ["status", "frame-arrives-test"]
    assert memo.replay(argv) is False
    monkeypatch.setattr(filehash, "tree_files", walk_then_a_frame_arrives)
    with recording() as reads:
        digest, _ = filehash.FileDigests(state).tree_digest(folder)
    memo.remember(argv, reads, f"{digest}\n")
    assert "3.jpg" in reads.listings[str(folder)]
    assert memo.replay(argv) is False


def test_a_file_named_like_a_pattern_that_appears_is_planned_in_full(project: tuple[Path, dict[str, str]]) -> None:
    """`data/b[12].txt` matches b1.txt and b2.txt, until a file of that very name exists: then it is that file."""
    cwd, env = project
    config = cwd / "hyperdcm.toml"
    config.write_text(config.read_text().replace('recordings = ["data/b*.txt"]', 'recordings = ["data/b[12].txt"]'))
    _cli(cwd, "-q", "run", "total", "--scene", "B", **env)
    cached, _ = _cli(cwd, "-q", "run", "total", "--scene", "B", **env)
    _, modules = _cli(cwd, "-q", "run", "total", "--scene", "B", **env)
    assert _replayed(modules)
    (cwd / "data" / "b[12].txt").write_text("40\n2")
    after, modules = _cli(cwd, "-q", "run", "total", "--scene", "B", **env)
    assert not _replayed(modules) and _built(after.stdout) > 0
    assert _entries(after.stdout) < _entries(cached.stdout)  # the scene holds one recording now, not two


# ---- what the fingerprint walks ---------------------------------------------------------------------


def test_installed_the_fingerprint_walks_the_projects_packages_not_all_of_site_packages(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A wheel install puts the packages in site-packages: walking every distribution there (25 000 files
    in this venv) made each replay slower than planning in full."""
    site = tmp_path / "site-packages"
    for name in ("pipeline", "torch"):
        (site / name).mkdir(parents=True)
        (site / name / "__init__.py").write_text("")
    monkeypatch.setattr(memo, "_PROJECT_ROOT", site)
    before = memo.code_fingerprint()
    time.sleep(0.01)
    (site / "torch" / "__init__.py").write_text("X = 1\n")  # another distribution's file: not walked
    assert memo.code_fingerprint() == before
    (site / "pipeline" / "__init__.py").write_text("X = 1\n")  # the project's own: walked
    assert memo.code_fingerprint() != before


def test_the_installed_package_list_is_pyprojects() -> None:
    import tomllib

    from tests.conftest import REPO

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    assert set(memo._OWN_PACKAGES) == {p.rstrip("*") for p in include}


def test_a_replayed_run_keeps_its_pins_for_another_projects_gc(project: tuple[Path, dict[str, str]], tmp_path: Path) -> None:
    """A replay does not run the runner, which pins the plan for other projects' `cache gc`: the pins
    must be reads of the record, and `run numbers` must not take the place of `run total`'s pin."""
    cwd, env = project
    other = tmp_path / "other"
    other.mkdir()
    (other / "hyperdcm.toml").write_text((cwd / "hyperdcm.toml").read_text().replace("offset = 1", "offset = 9"))
    env = {**env, "HYPERDCM_ARTIFACTS": str(tmp_path / "shared")}
    _cli(cwd, "run", "total", **env)
    _cli(cwd, "run", "total", **env)  # fully cached: writes the record
    _cli(cwd, "run", "numbers", **env)
    proc, modules = _cli(cwd, "run", "total", **env)
    assert _built(proc.stdout) == 0
    kept = {m.parent.name for m in (tmp_path / "shared").rglob("manifest.json")}
    (other / "data").symlink_to(cwd / "data")
    _cli(other, "cache", "gc", "--grace", "0", "--yes", **env)
    assert {m.parent.name for m in (tmp_path / "shared").rglob("manifest.json")} == kept


# ---- files another machine changes ---------------------------------------------------------------
MOUNTINFO = """\
26 32 0:24 / /proc rw,relatime - proc proc rw
32 1 8:1 / / rw,relatime - ext4 /dev/sda1 rw
40 32 0:52 / /mnt/data rw,relatime - nfs4 server:/export rw,vers=4.2
41 32 0:53 / /mnt/share rw,relatime - cifs //server/share rw
42 32 0:54 / /home/u/remote rw,nosuid - fuse.sshfs u@host:/ rw
43 32 0:55 / /mnt/lustre rw - lustre 10.0.0.1@tcp:/fs rw
44 30 0:27 / /dev/shm rw,relatime - tmpfs tmpfs rw
garbage line
"""


def test_the_network_file_systems_are_read_from_the_mount_table() -> None:
    assert memo.network_devices(MOUNTINFO) == {os.makedev(0, 52), os.makedev(0, 53), os.makedev(0, 54), os.makedev(0, 55)}
    assert memo.network_devices("") == set()


def test_a_mount_point_named_in_bytes_that_are_no_utf_8_is_read_past(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel writes mount points' names as they are: one in Latin-1 made every command that keeps a record
    end in "unexpected UnicodeDecodeError" after printing its answer."""
    table = tmp_path / "mountinfo"
    table.write_bytes(MOUNTINFO.encode() + b"45 32 0:56 / /media/u/donn\xe9es rw - nfs server:/x rw\n")
    monkeypatch.setattr(memo, "MOUNT_TABLE", table)
    assert os.makedev(0, 56) in memo.network_devices() and os.makedev(0, 52) in memo.network_devices()


def test_a_command_that_read_a_file_on_a_network_file_system_keeps_no_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """NFS clients answer stat from an attribute cache for up to a minute: a record could replay an answer
    another machine's change had made stale."""
    state = _state(tmp_path, monkeypatch)
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    data = tmp_path / "data"
    data.mkdir()
    (data / "a.mcap").write_bytes(b"x")
    argv = ["status", "network-file-system-test"]
    memo.replay(argv)  # the command starts, its code fingerprinted
    with recording() as reads:
        saw_file(data / "a.mcap")
    here = os.stat(data).st_dev
    monkeypatch.setattr(memo, "network_devices", lambda: {here})  # the folder's device is a network mount
    memo.remember(argv, reads, "1 cached\n")
    assert list(state.rglob("rerun/*/*.json")) == []
    monkeypatch.setattr(memo, "network_devices", lambda: {here + 1})  # another device is: a record as usual
    memo.remember(argv, reads, "1 cached\n")
    assert len(list(state.rglob("rerun/*/*.json"))) == 1


def test_a_command_that_found_a_file_missing_on_a_network_file_system_keeps_no_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A file absent here may already be on the NFS server: its absence comes through the same attribute cache,
    so a record of "no such recording" could replay after another machine wrote it."""
    state = _state(tmp_path, monkeypatch)
    monkeypatch.setattr(memo, "_code_at_start", None, raising=False)
    data = tmp_path / "data"
    data.mkdir()
    argv = ["status", "network-file-system-missing-test"]
    memo.replay(argv)
    with recording() as reads:
        saw_file(data / "later" / "a.mcap")  # neither the file nor its folder exists yet
    here = os.stat(data).st_dev
    monkeypatch.setattr(memo, "network_devices", lambda: {here})
    memo.remember(argv, reads, "no data\n")
    assert list(state.rglob("rerun/*/*.json")) == []
    monkeypatch.setattr(memo, "network_devices", lambda: {here + 1})
    memo.remember(argv, reads, "no data\n")
    assert len(list(state.rglob("rerun/*/*.json"))) == 1


def test_a_record_is_for_the_machine_that_made_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """A home folder on NFS holds one state folder for every machine that mounts it."""
    argv = ["status"]
    monkeypatch.setattr(memo.socket, "gethostname", lambda: "node-1")
    one = memo.invocation_key(argv)
    monkeypatch.setattr(memo.socket, "gethostname", lambda: "node-2")
    assert memo.invocation_key(argv) != one
