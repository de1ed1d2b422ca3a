"""The command line as a user meets it: errors, cache commands, status, config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import run_cli


def _one_line_error(proc, *needles: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr and len(err.splitlines()) == 1, proc.stderr
    for n in needles:
        assert n in err, err


def test_unknown_config_key_is_a_one_line_error(toy_project: Path) -> None:
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace("offset = 1", "offset = 1\nofset = 2"))
    _one_line_error(run_cli(["run", "toy", "--dry-run"], toy_project), "hyperdcm.toml", "stages.squares.ofset", "unknown key")


def test_wrong_type_is_a_one_line_error(toy_project: Path) -> None:
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace("offset = 1", 'offset = "lots"'))
    _one_line_error(run_cli(["status"], toy_project), "stages.squares.offset", "integer", "'lots'")


def test_unknown_scene_and_stage_and_project_key(toy_project: Path) -> None:
    _one_line_error(run_cli(["run", "toy", "--scene", "Z"], toy_project), "scene 'Z'", "declared: A, B")
    _one_line_error(run_cli(["run", "nosuch"], toy_project), "unknown stage or target 'nosuch'")
    _one_line_error(run_cli(["run", "toy", "--set", "store.colour=red"], toy_project), "store.colour")
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text() + "\n[stages.nosuch]\nx = 1\n")
    _one_line_error(run_cli(["status"], toy_project), "[stages.nosuch]")


def test_bad_toml_and_missing_recording(toy_project: Path) -> None:
    cfg = toy_project / "hyperdcm.toml"
    text = cfg.read_text()
    cfg.write_text(text + "\n[scenes.C\n")
    _one_line_error(run_cli(["status"], toy_project), "not valid TOML")
    cfg.write_text(text.replace("data/a.txt", "data/missing.txt"))
    proc = run_cli(["run", "toy", "--scene", "A"], toy_project)
    assert proc.returncode == 3 and "data/missing.txt: recording not found" in proc.stderr and "Traceback" not in proc.stderr


def test_an_unexpected_exception_is_two_lines_and_a_saved_traceback(toy_project: Path, tmp_path: Path) -> None:
    state = tmp_path / "state-dir"
    proc = run_cli(["run", "toy", "--scene", "A"], toy_project, TOY_BUG="A", HYPERDCM_DEBUG="", HYPERDCM_STATE_DIR=str(state))
    assert proc.returncode == 70, (proc.stdout, proc.stderr)
    err = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr and len(err) == 2, proc.stderr
    assert err[0] == "error: unexpected KeyError: 'a key nobody set'"
    saved = sorted((state / "errors").glob("*.txt"))
    assert len(saved) == 1 and str(saved[0]) in err[1] and "HYPERDCM_DEBUG=1" in err[1]
    text = saved[0].read_text()
    assert text.startswith("hyperdcm-pipe run toy --scene A") and "Traceback" in text and "toy_stages.py" in text
    # what was finished before the bug stays; nothing half-written is left as an entry
    assert "0 damaged" in run_cli(["cache", "verify"], toy_project, HYPERDCM_STATE_DIR=str(state), check=True).stdout
    debug = run_cli(["run", "toy", "--scene", "A"], toy_project, TOY_BUG="A", HYPERDCM_DEBUG="1", HYPERDCM_STATE_DIR=str(state))
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "KeyError" in debug.stderr
    assert len(list((state / "errors").glob("*.txt"))) == 1, "HYPERDCM_DEBUG prints the traceback instead of saving it"


def test_no_config_says_how_to_make_one(tmp_path: Path) -> None:
    _one_line_error(run_cli(["status"], tmp_path), "hyperdcm-pipe init")


def test_dry_run_after_run_is_all_hit_and_verify_repairs(toy_project: Path) -> None:
    run_cli(["run", "toy"], toy_project, check=True)
    dry = run_cli(["run", "toy", "--dry-run"], toy_project, check=True)
    assert "9 HIT, 0 MISS" in dry.stdout
    status = run_cli(["status"], toy_project, check=True)
    assert status.stdout.count("1/1") == 3 and status.stdout.count("2/2") == 3

    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)
    assert len(ls["entries"]) == 9
    squares_a = next(e for e in ls["entries"] if e["stage"] == "squares" and e["scene"] == "A")
    show = json.loads(run_cli(["cache", "show", squares_a["key"][:10]], toy_project, check=True).stdout)
    assert show["config"] == {"offset": 1} and show["inputs"]["numbers"]
    part = Path(show["path"]) / show["files"][0]["name"]
    data = bytearray(part.read_bytes())
    data[len(data) // 3] ^= 0x01
    part.write_bytes(bytes(data))
    total_b = next(e for e in ls["entries"] if e["stage"] == "total" and e["recording"] == "data/b2.txt")
    mpath = Path(json.loads(run_cli(["cache", "show", total_b["key"]], toy_project, check=True).stdout)["path"]) / "manifest.json"
    mpath.write_text(mpath.read_text()[:40])

    total_a = next(e for e in ls["entries"] if e["stage"] == "total" and e["scene"] == "A")
    reread = run_cli(["run", "total", "--scene", "A", "--force"], toy_project)  # reads the damaged squares part
    assert reread.returncode == 4, (reread.stdout, reread.stderr)
    assert f"part file {show['files'][0]['name']} does not match its sha256" in reread.stderr and "cache verify" in reread.stderr
    assert len(reread.stderr.strip().splitlines()) == 1
    again = json.loads(run_cli(["cache", "show", total_a["key"]], toy_project, check=True).stdout)
    assert again["created"] == total_a["created"]  # the good entry was not replaced by one built from damage

    verify = run_cli(["cache", "verify"], toy_project)
    assert verify.returncode == 1
    assert f"DAMAGED squares/{squares_a['key']}" in verify.stdout and "sha256" in verify.stdout
    assert f"total/{total_b['key']}" in verify.stdout and "manifest.json is unreadable" in verify.stdout
    assert f"REBUILD total/{total_a['key']}: built from damaged {squares_a['key'][:12]}" in verify.stdout
    assert "6 ok, 2 damaged, 1 built from damaged ones (damaged ones moved out, those built from them marked" in verify.stdout
    # total A's own bytes are sound: it is marked for rebuild, not moved out, and stays readable
    kept = json.loads(run_cli(["cache", "show", total_a["key"]], toy_project, check=True).stdout)
    assert kept["created"] == total_a["created"] and Path(kept["path"], kept["files"][0]["name"]).is_file()
    again = run_cli(["cache", "verify"], toy_project, check=True)  # nothing damaged is left; the mark still is
    assert f"REBUILD total/{total_a['key']}: built from damaged {squares_a['key'][:12]} (marked earlier)" in again.stdout
    assert "6 ok, 0 damaged, 1 built from damaged ones" in again.stdout
    dry = run_cli(["run", "toy", "--dry-run"], toy_project, check=True, COLUMNS="300")  # the reason on one line
    assert "6 HIT, 3 MISS" in dry.stdout and f"built from damaged {squares_a['key'][:12]} (marked by `cache verify`)" in dry.stdout
    rerun = run_cli(["run", "toy"], toy_project, check=True)
    assert "3 built" in rerun.stdout
    rebuilt = json.loads(run_cli(["cache", "show", total_a["key"]], toy_project, check=True).stdout)
    assert rebuilt["created"] != total_a["created"]  # rebuilt in place, under the same key
    clean = run_cli(["cache", "verify"], toy_project, check=True).stdout
    assert "9 ok, 0 damaged" in clean and "REBUILD" not in clean  # the mark went with the rebuild
    assert "9 HIT, 0 MISS" in run_cli(["run", "toy", "--dry-run"], toy_project, check=True).stdout


def test_gc_removes_unreachable_entries_with_their_manifests(toy_project: Path) -> None:
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    run_cli(["run", "toy", "--scene", "A", "--set", "squares.offset=7"], toy_project, check=True)
    assert len(list((toy_project / "artifacts").rglob("manifest.json"))) == 5
    dry = run_cli(["cache", "gc", "--dry-run", "--grace", "0"], toy_project, check=True)
    assert "2 entries" in dry.stdout and dry.stdout.count("would remove") == 2
    assert len(list((toy_project / "artifacts").rglob("manifest.json"))) == 5
    config = toy_project / "hyperdcm.toml"
    good = config.read_text()
    config.write_text(good.replace("[scenes.B]", "[scenes.A.stages.squares]\nofset = 7\n\n[scenes.B]"))
    typo = run_cli(["cache", "gc", "--grace", "0", "-y"], toy_project)
    assert typo.returncode == 2 and "ofset" in typo.stderr, typo.stderr  # a typo in one scene's table deletes nothing
    assert len(list((toy_project / "artifacts").rglob("manifest.json"))) == 5
    config.write_text(good)
    keep = run_cli(["cache", "gc", "--dry-run", "--grace", "0", "--keep-latest", "1"], toy_project, check=True)
    assert "0 entries" in keep.stdout  # the offset=7 entries are the newest of their stage
    refused = run_cli(["cache", "gc", "--grace", "0"], toy_project)
    assert refused.returncode == 2 and "--yes" in refused.stderr
    for grace in ("nan", "-5"):  # age < nan is never true: a nan grace would protect no writer's staging dir
        bad = run_cli(["cache", "gc", "--grace", grace, "--yes"], toy_project)
        assert bad.returncode == 2 and "'--grace'" in bad.stderr, bad.stderr
    assert len(list((toy_project / "artifacts").rglob("manifest.json"))) == 5
    run_cli(["cache", "gc", "--grace", "0", "--yes"], toy_project, check=True)
    left = list((toy_project / "artifacts").rglob("manifest.json"))
    assert len(left) == 3 and not any((toy_project / "artifacts" / ".trash").iterdir())
    assert "3 HIT, 0 MISS" in run_cli(["run", "toy", "--scene", "A", "--dry-run"], toy_project, check=True).stdout


@pytest.mark.parametrize("inner", [".trash", ".staging", ".partial", "squares"])
def test_no_store_command_follows_a_symlink_out_of_the_store(toy_project: Path, tmp_path: Path, inner: str) -> None:
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    run_cli(["run", "toy", "--scene", "A", "--set", "squares.offset=7"], toy_project, check=True)
    store = toy_project / "artifacts"
    outside = tmp_path / "precious"
    (outside / "sub").mkdir(parents=True)
    (outside / "keep.txt").write_text("mine")
    (outside / "sub" / "deep.txt").write_text("mine too")
    before = sorted((p.relative_to(outside), p.read_bytes() if p.is_file() else b"") for p in outside.rglob("*"))
    target = store / inner
    if target.exists():
        import shutil

        shutil.rmtree(target)
    target.symlink_to(outside, target_is_directory=True)
    for args in (["cache", "gc", "--grace", "0", "-y"], ["cache", "ls"], ["run", "toy", "--scene", "A"]):
        proc = run_cli(args, toy_project)
        after = sorted((p.relative_to(outside), p.read_bytes() if p.is_file() else b"") for p in outside.rglob("*"))
        assert after == before, args
        assert proc.returncode == 4, (args, proc.returncode, proc.stderr)
        err = proc.stderr.strip()
        assert len(err.splitlines()) == 1 and f"{target}: is a symbolic link" in err and "never follows links" in err, err


def test_config_show_resolves_defaults_and_overrides(toy_project: Path) -> None:
    out = run_cli(["config", "show", "--format", "json", "--set", "numbers.scale=3"], toy_project, check=True)
    cfg = json.loads(out.stdout)
    assert cfg["stages"]["numbers"] == {"scale": 3, "batch_rows": 1000, "sleep_per_batch_s": 0.0}
    assert cfg["stages"]["squares"] == {"offset": 1}
    assert cfg["store"]["path"] == str(toy_project / "artifacts")


def test_artifacts_flag_and_env_choose_the_store(toy_project: Path, tmp_path: Path) -> None:
    other = tmp_path / "elsewhere"
    run_cli(["--artifacts", str(other), "run", "numbers", "--scene", "A"], toy_project, check=True)
    assert len(list(other.rglob("manifest.json"))) == 1
    env_store = tmp_path / "viaenv"
    run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True, HYPERDCM_ARTIFACTS=str(env_store))
    assert len(list(env_store.rglob("manifest.json"))) == 1
    assert not (toy_project / "artifacts").exists()


@pytest.mark.parametrize("args", [["--help"], ["--version"], ["status"], ["status", "--format", "json"], ["cache", "ls"], ["cache", "ls", "--current", "--paths"], ["run", "toy", "--scene", "A"]])
def test_light_commands_import_no_torch(toy_project: Path, args: list[str]) -> None:
    """Nor pyarrow: planning reads manifests (JSON) and keys, so a cached run and status never build an Arrow schema."""
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    probe = (
        "import sys, runpy; sys.argv = ['hyperdcm-pipe', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('cli.app', run_name='__main__')\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('torch', 'transformers', 'torch_geometric', 'diffusers', 'cv2', 'pyarrow') if m in sys.modules]\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    import subprocess
    import sys

    from tests.conftest import cli_env

    proc = subprocess.run([sys.executable, "-c", probe, *args], cwd=toy_project, env=cli_env(), capture_output=True, text=True)
    assert "HEAVY []" in proc.stderr, proc.stderr
