"""Hostile configs and a hostile machine: each is its documented exit code and one line, never exit 70."""

from __future__ import annotations

import errno
import os
import resource
import subprocess
from pathlib import Path

import pytest

from pipeline.errors import StoreError, environment_failure
from tests.conftest import CLI, REPO, cli_env, run_cli


def _one_line(proc: subprocess.CompletedProcess[str], code: int, *needles: str) -> str:
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and len(err.splitlines()) == 1, proc.stderr
    for n in needles:
        assert n in err, err
    return err


def _config(project: Path, extra: str) -> None:
    cfg = project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text() + extra)


@pytest.mark.parametrize(
    "extra, needles",
    [
        ("", ["'stages.squares.offset'", "expected a number, not a boolean"]),  # offset = true via --set below
        ("\n[scenes.'a/b']\nrecordings = ['data/a.txt']\n", ["scene id 'a/b' is not allowed"]),
        ("\n[scenes.'..']\nrecordings = ['data/a.txt']\n", ["scene id '..' is not allowed"]),
        ("\n[store]\nlease_ttl_s = " + "9" * 5000 + "\n", ["hyperdcm.toml: a value cannot be read", "4300"]),
    ],
)
def test_bad_values_are_config_errors(toy_project: Path, extra: str, needles: list[str]) -> None:
    _config(toy_project, extra)
    args = ["run", "toy", "--dry-run"] + (["--set", "squares.offset=true"] if not extra else [])
    _one_line(run_cli(args, toy_project), 2, *needles)
    assert not (toy_project / "artifacts").exists()  # nothing was planned, nothing written


def test_store_booleans_and_overrides_of_absurd_size(toy_project: Path) -> None:
    _one_line(run_cli(["run", "toy", "--dry-run", "--set", "store.lease_ttl_s=true"], toy_project), 2, "'store.lease_ttl_s'", "not a boolean")
    _one_line(run_cli(["run", "toy", "--dry-run", "--set", "squares.offset=" + "1" * 5000], toy_project), 2, "--set", "cannot be read")
    assert "MISS" in run_cli(["run", "toy", "--dry-run", "--set", "squares.offset=2"], toy_project, check=True).stdout  # a number still is one


def test_unreadable_config_paths(toy_project: Path, tmp_path: Path) -> None:
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[project]\nname = \"caf\xe9\"\n")
    _one_line(run_cli(["--config", str(bad), "status"], toy_project), 2, "latin1.toml: not UTF-8 text")
    _one_line(run_cli(["--config", str(tmp_path), "status"], toy_project), 2, "is a directory, not a config file")


def test_bad_arguments(toy_project: Path) -> None:
    run_cli(["run", "toy"], toy_project, check=True)
    _one_line(run_cli(["cache", "ls", "--stage", "../.."], toy_project), 2, "--stage '../..': unknown stage")
    assert run_cli(["train", "--method", "none", "--threads", "0"], toy_project).returncode == 2
    assert run_cli(["eval", "online", "x", "--threads", "0"], toy_project).returncode == 2


def test_a_file_size_limit_is_a_store_error_and_the_rerun_finishes(toy_project: Path) -> None:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))

    proc = subprocess.run([*CLI, "run", "toy"], cwd=toy_project, env=cli_env(HYPERDCM_DEBUG=""), capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert proc.returncode == 4, (proc.stdout, proc.stderr)
    assert "error: " in proc.stderr and "File too large" in proc.stderr and "lift the file-size limit" in proc.stderr
    assert not list((toy_project / "artifacts").rglob("manifest.json"))  # nothing half-written was committed
    run_cli(["run", "toy"], toy_project, check=True)
    assert "0 damaged" in run_cli(["cache", "verify"], toy_project, check=True).stdout


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EACCES])
def test_machine_failures_map_to_store_errors(code: int) -> None:
    import os

    err = environment_failure(OSError(code, os.strerror(code), "/store/t/ab/key/part-00000.parquet"))
    assert isinstance(err, StoreError) and err.exit_code == 4
    failed = "access denied" if code == errno.EACCES else "cannot write"  # a permission is not a full disk
    assert str(err).startswith(f"/store/t/ab/key/part-00000.parquet: {failed} (")
    # pyarrow's form: no errno, the system's words in the message
    text = environment_failure(OSError(f"Error writing bytes to file. Detail: [errno {code}] {os.strerror(code)}"))
    assert isinstance(text, StoreError) and text.exit_code == 4
    assert str(text).startswith(f"{failed} (Error writing bytes to file. Detail: [errno {code}]")
    assert str(text).split("); ", 1)[1] == str(err).split("); ", 1)[1]  # the same fix as for the errno it names
    assert environment_failure(FileNotFoundError(errno.ENOENT, "No such file or directory", "x")) is None


def test_a_read_only_store_is_a_store_error(toy_project: Path) -> None:
    # /sys is mounted read-only for a container's processes, root included
    proc = run_cli(["--artifacts", "/sys/hyperdcm-test-store", "run", "toy"], toy_project, HYPERDCM_DEBUG="")
    if proc.returncode == 0:  # pragma: no cover - a machine where /sys is writable
        pytest.skip("/sys is writable here")
    _one_line(proc, 4, "/sys/hyperdcm-test-store")


def test_hostile_checkpoints_are_store_errors(toy_project: Path, tmp_path: Path) -> None:
    """`memory show` on a run whose checkpoint is garbage, a pickle that runs code, or the wrong shape."""
    import pickle
    import torch

    from training.checkpoint import CheckpointError, load_checkpoint

    class Boom:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (os_system, ("touch " + str(tmp_path / "pwned"),))

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00" * 100)
    evil = tmp_path / "evil.pt"
    with open(evil, "wb") as f:
        pickle.dump(Boom(), f)
    alist = tmp_path / "list.pt"
    torch.save([1, 2, 3], alist)
    wrong = tmp_path / "wrong.pt"
    torch.save({"format": 99}, wrong)
    for path, needle in ((garbage, "not a checkpoint"), (evil, "not a checkpoint"), (alist, "holds a list"), (wrong, "checkpoint format 99")):
        with pytest.raises(CheckpointError, match=needle) as info:
            load_checkpoint(path)
        assert info.value.exit_code == 4
    assert not (tmp_path / "pwned").exists()


def os_system(cmd: str) -> int:  # what a hostile pickle would call
    import os

    return os.system(cmd)


def test_ctrl_c_says_it_was_interrupted_and_the_rerun_resumes(toy_project: Path) -> None:
    import signal
    import time

    # 10 batches of 1 s: the interrupt lands mid-stage even on a loaded machine
    slow = ["--set", "numbers.batch_rows=10", "--set", "numbers.sleep_per_batch_s=1.0"]
    # a shell without job control starts background jobs with SIGINT ignored, and Python keeps an
    # ignored SIGINT ignored: give the CLI the default disposition, as a terminal would
    proc = subprocess.Popen(
        [*CLI, "run", "numbers", "--scene", "A", *slow], cwd=toy_project, env=cli_env(), stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    staging = toy_project / "artifacts" / ".staging"
    deadline = time.monotonic() + 120
    while not (staging.exists() and any(staging.iterdir())):  # the stage is running
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted; finished entries are kept and the next run resumes from them" in err
    assert not list((toy_project / "artifacts").rglob("manifest.json"))  # nothing half-built was committed
    assert "1 built" in run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True).stdout


def test_an_unreadable_recording_is_a_source_error(toy_project: Path, monkeypatch: pytest.MonkeyPatch, toy_runner) -> None:  # type: ignore[no-untyped-def]
    """A recording the user may not read is the input's fault (exit 3, naming it), not the store's (exit 4)."""
    import os

    from pipeline.errors import SourceError
    from pipeline.filehash import FileDigests

    def denied(self, path):  # type: ignore[no-untyped-def]
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    monkeypatch.setattr(FileDigests, "digest", denied)
    with pytest.raises(SourceError, match=r"a\.txt: cannot read the recording \(Permission denied\)") as info:
        toy_runner().plan("toy", scenes=["A"])
    assert info.value.exit_code == 3


def test_access_denied_names_who_owns_the_path_and_its_mode(tmp_path: Path) -> None:
    import grp
    import os
    import pwd

    part = tmp_path / "store" / "t" / "part-00000.parquet"
    part.parent.mkdir(parents=True)
    part.write_bytes(b"x")
    part.chmod(0o640)
    st = part.stat()
    owner = f"{pwd.getpwuid(st.st_uid).pw_name}:{grp.getgrgid(st.st_gid).gr_name}"
    err = environment_failure(PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(part)))
    assert err is not None and f"; it is owned by {owner}, mode 0640)" in str(err)
    assert "its owner (or an admin) must give this user read and write access" in str(err)
    # a file that is not there yet: the folder that refused it
    missing = part.parent / "new.json"
    err = environment_failure(PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(missing)))
    assert err is not None and f"; {part.parent} is owned by {owner}, mode " in str(err)


def test_a_state_folder_that_is_a_file_costs_the_memos_never_the_command(toy_project: Path, tmp_path: Path) -> None:
    """HYPERDCM_STATE_DIR naming a file: `status` printed its answer, then exit 70 (and JSON on stdout with it)."""
    import json

    afile = tmp_path / "afile"
    afile.write_text("")
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    for fmt in ([], ["--format", "json"]):
        proc = run_cli(["status", *fmt], toy_project, HYPERDCM_STATE_DIR=str(afile))
        assert proc.returncode == 0 and "unexpected" not in proc.stderr, proc.stderr
        assert f"warning: {afile}/filehash.sqlite: file digest memo unusable" in proc.stderr and f"{afile} is a file, not a folder" in proc.stderr
        assert "RuntimeWarning" not in proc.stderr  # one line, as every message of the CLI
        if fmt:
            json.loads(proc.stdout)


@pytest.mark.parametrize(
    ("source", "says"),
    [
        ("def x(:\n", "importing 'brokenplug' failed (SyntaxError at brokenplug.py line 1"),
        ("raise RuntimeError('needs a GPU')\n", "importing 'brokenplug' failed (RuntimeError: needs a GPU); fix the plugin"),
        ("STAGE_SPECS = {'foo': 'brokenplug:Nope'}\n", "stage 'foo' = 'brokenplug:Nope': module brokenplug has no attribute 'Nope'"),
        ("STAGE_SPECS = {'foo': 'no_such_module_q:X'}\n", "stage 'foo' = 'no_such_module_q:X': importing no_such_module_q failed"),
    ],
)
def test_a_broken_plugin_is_the_plugins_error_in_one_line(toy_project: Path, source: str, says: str) -> None:
    """A plugin's SyntaxError, or a spec naming a missing class, was exit 70 'a bug in hyperdcm-pipe'."""
    (toy_project / "brokenplug.py").write_text(source)
    cfg = toy_project / "hyperdcm.toml"
    text = cfg.read_text()
    assert "plugins = [" in text
    cfg.write_text(text.replace("plugins = [", 'plugins = ["brokenplug", ', 1))
    args = ["run", "foo", "--dry-run"] if "STAGE_SPECS" in source else ["status"]
    proc = run_cli(args, toy_project, PYTHONPATH=f"{REPO}{os.pathsep}{toy_project}")
    assert proc.returncode == 2 and says in proc.stderr and "unexpected" not in proc.stderr, proc.stderr


@pytest.mark.parametrize(
    ("args", "env", "named"),
    [
        (["run", "toy", "--dry-run", "--set", 'scenes.A.recordings=["~nouserxyz/a.mcap"]'], {}, "scenes.A.recordings: '~nouserxyz/a.mcap'"),
        (["status", "--set", 'store.path="~nouserxyz/s"'], {}, "store.path: '~nouserxyz/s'"),
        (["--artifacts", "~nouserxyz/s", "status"], {}, "--artifacts"),
        (["cache", "ls"], {"HYPERDCM_ARTIFACTS": "~nouserxyz/s"}, "HYPERDCM_ARTIFACTS"),
    ],
)
def test_a_home_of_no_such_user_is_named_where_it_was_written(toy_project: Path, args: list[str], env: dict[str, str], named: str) -> None:
    """`~nouser/...` was an unexpected RuntimeError ('Could not determine home directory'), exit 70."""
    proc = run_cli(args, toy_project, HYPERDCM_DEBUG="", **env)
    assert proc.returncode == 2 and named in proc.stderr and "no user 'nouserxyz'" in proc.stderr, proc.stderr
