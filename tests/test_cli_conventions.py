"""CLI conventions a user brings from git, dvc and hf: --version, completion, -h, -v/-q,
JSON for scripts, help text printed as written, and a backend failure's own exit code."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from cli.app import app
from tests.conftest import REPO, run_cli


def _commands(group: object, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], object]]:
    """Every (command path, click command) of the app, groups included."""
    out = [(path, group)]
    for name, sub in sorted(getattr(group, "commands", {}).items()):
        out += _commands(sub, (*path, name))
    return out


COMMANDS = _commands(get_command(app))


def test_version_is_the_installed_version_without_a_project(tmp_path: Path) -> None:
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    proc = run_cli(["--version"], tmp_path, check=True)  # no hyperdcm.toml here: nothing is opened
    assert proc.stdout == f"hyperdcm-pipe {declared}\n" and proc.stderr == ""


def test_show_completion_prints_a_bash_script_that_completes(tmp_path: Path) -> None:
    script = run_cli(["--show-completion", "bash"], tmp_path, check=True).stdout
    assert "complete -o default -F _hyperdcm_pipe_completion hyperdcm-pipe" in script
    assert "_HYPERDCM_PIPE_COMPLETE=complete_bash" in script
    # what the script asks the program when the user presses TAB after "hyperdcm-pipe cache "
    env = {"_HYPERDCM_PIPE_COMPLETE": "complete_bash", "COMP_WORDS": "hyperdcm-pipe cache ", "COMP_CWORD": "2"}
    words = run_cli([], tmp_path, check=True, **env).stdout.split()
    assert words == ["ls", "show", "verify", "gc"]
    # the shell named is the one served, whichever shell (or none) started the command
    assert run_cli(["--show-completion", "zsh"], tmp_path, check=True).stdout.startswith("#compdef hyperdcm-pipe")
    assert run_cli(["--show-completion", "tcsh"], tmp_path).returncode == 2


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=lambda p: " ".join(p) or "root")
def test_dash_h_is_help_on_every_command(path: tuple[str, ...]) -> None:
    runner = CliRunner()
    short = runner.invoke(app, [*path, "-h"], prog_name="hyperdcm-pipe")
    long = runner.invoke(app, [*path, "--help"], prog_name="hyperdcm-pipe")
    assert short.exit_code == 0, short.output
    assert short.output.startswith(f"Usage: hyperdcm-pipe {' '.join(path)}".rstrip())
    assert short.output == long.output


def _flat(text: str) -> str:
    return " ".join(text.split())  # help is wrapped at the terminal's width


def test_help_text_keeps_brackets_and_angle_brackets(tmp_path: Path) -> None:
    text = _flat(run_cli(["run", "--help"], tmp_path, check=True).stdout)
    assert "pip install 'hyperdcm-pipe[ray]'" in text and "Default: [executor] kind." in text
    runner = CliRunner()
    checked = 0
    for path, cmd in COMMANDS:
        tokens = [t for p in getattr(cmd, "params", []) for t in re.findall(r"\[[^\]\s]+\]|<[^>\s]+>", getattr(p, "help", None) or "")]
        if not tokens:
            continue
        shown = _flat(runner.invoke(app, [*path, "--help"], prog_name="hyperdcm-pipe").output)
        for t in tokens:
            assert t in shown, (path, t)
            checked += 1
    assert checked >= 6  # [ray], [executor], <store>, <run>, <scene>, ...


def test_status_json_has_the_documented_keys_and_agrees_with_the_table(toy_project: Path) -> None:
    run_cli(["run", "toy", "--scene", "A"], toy_project, check=True)
    proc = run_cli(["status", "--format", "json"], toy_project, check=True)
    doc = json.loads(proc.stdout)  # nothing else on stdout
    assert set(doc) == {"store", "stages", "scenes", "cells", "errors"}
    toy = ["numbers", "squares", "total"]  # the built-in stages are listed too, with nothing built
    assert [s for s in doc["stages"] if s in toy] == toy and doc["scenes"] == ["A", "B"] and doc["errors"] == []
    assert doc["store"] == str(toy_project / "artifacts")
    cells = {(c["stage"], c["scene"]): (c["built"], c["total"]) for c in doc["cells"]}
    assert len(cells) == len(doc["cells"]) == 2 * len(doc["stages"])
    assert {k: v for k, v in cells.items() if k[0] in toy} == {(s, "A"): (1, 1) for s in toy} | {(s, "B"): (0, 2) for s in toy}

    # a scene that cannot be planned is reported in "errors", and stdout still parses
    cfg = toy_project / "hyperdcm.toml"
    cfg.write_text(cfg.read_text().replace("data/b2.txt", "data/gone.txt"))
    doc = json.loads(run_cli(["status", "--format", "json"], toy_project, check=True).stdout)
    assert [e["scene"] for e in doc["errors"]] == ["B"] and "data/gone.txt" in doc["errors"][0]["error"]
    assert {c["scene"] for c in doc["cells"]} == {"A"}
    assert run_cli(["status", "--format", "yaml"], toy_project).returncode == 2


def test_dry_run_json_lists_every_entry_with_the_keys_cache_ls_has(toy_project: Path) -> None:
    before = json.loads(run_cli(["run", "toy", "--dry-run", "--format", "json"], toy_project, check=True).stdout)
    assert set(before) == {"targets", "store", "entries", "hits", "misses"}
    assert before["targets"] == ["total"] and (before["hits"], before["misses"]) == (0, 9)  # the stages "toy" stands for
    assert {tuple(sorted(e)) for e in before["entries"]} == {("key", "reason", "recording", "scene", "stage", "status")}
    assert all(e["status"] == "MISS" and e["reason"] for e in before["entries"])
    run_cli(["run", "toy"], toy_project, check=True)
    after = json.loads(run_cli(["run", "toy", "-n", "--format", "json"], toy_project, check=True).stdout)
    assert (after["hits"], after["misses"]) == (9, 0)
    ls = json.loads(run_cli(["cache", "ls", "--format", "json"], toy_project, check=True).stdout)
    assert {e["key"] for e in after["entries"]} == {e["key"] for e in ls["entries"]}  # full keys, joinable
    refused = run_cli(["run", "toy", "--format", "json"], toy_project)
    assert refused.returncode == 2 and "--dry-run" in refused.stderr


def test_quiet_prints_the_summary_only_and_counts_the_warnings(toy_project: Path) -> None:
    proc = run_cli(["-q", "run", "toy", "--scene", "A"], toy_project, check=True, TOY_WARN="A")
    assert proc.stdout.count("\n") == 1 and proc.stdout.startswith("3 built, 0 reused from another process, 0 cached")
    err = proc.stderr.strip().splitlines()
    numbers = next(e for e in json.loads(run_cli(["run", "toy", "-n", "--format", "json"], toy_project, check=True).stdout)["entries"] if e["stage"] == "numbers" and e["scene"] == "A")
    assert len(err) == 1 and err[0].startswith("1 warning not shown (-q)") and numbers["key"][:12] in err[0], proc.stderr
    shown = json.loads(run_cli(["cache", "show", numbers["key"]], toy_project, check=True).stdout)
    assert shown["report"]["warnings"] == ["numbers: 100 values, a warning for the tests"]  # kept where the note says

    normal = run_cli(["run", "toy", "--scene", "A", "--force", "--set", "numbers.scale=2"], toy_project, check=True, TOY_WARN="A")
    assert "warning numbers[A:data/a.txt]: numbers: 100 values" in normal.stderr and normal.stderr.count("✓") == 3


def test_verbose_says_what_is_cached_and_why_the_rest_is_built(toy_project: Path) -> None:
    run_cli(["run", "numbers", "--scene", "A"], toy_project, check=True)
    proc = run_cli(["-v", "run", "toy", "--scene", "A"], toy_project, check=True)
    assert re.search(r"cached numbers\[A:data/a\.txt\] [0-9a-f]{12}", proc.stderr), proc.stderr
    assert re.search(r"build +squares\[A:data/a\.txt\] [0-9a-f]{12}: not built yet", proc.stderr), proc.stderr
    assert proc.stdout.startswith("2 built, 0 reused from another process, 1 cached")
    both = run_cli(["-v", "-q", "status"], toy_project)
    assert both.returncode == 2 and both.stderr.strip() == "error: -v/--verbose and -q/--quiet contradict each other; pass one of them"


def test_a_backend_that_gives_up_exits_10(tmp_path: Path) -> None:
    from tests.caption_plugin import jpeg, project, synthetic_scene
    from tests.openai_stub import OpenAIStub

    images = [jpeg(synthetic_scene(i)) for i in range(4)]
    with OpenAIStub(responder=lambda body: 503) as stub:
        toml = f'\n[stages.caption]\nbackend = "openai"\n[stages.caption.openai]\nbase_url = "{stub.base_url}"\nmodel = "vl"\nmax_retries = 0\n'
        root = project(tmp_path, images, toml)
        proc = run_cli(["run", "caption"], root, HYPERDCM_DEBUG="")
    assert proc.returncode == 10, (proc.stdout, proc.stderr)
    err = proc.stderr.strip().splitlines()[-1]
    assert err.startswith("error: caption: 4 of 4 distinct frames failed (last error: HTTP 503") and "max_failed_fraction" in err
    readme = (REPO / "README.md").read_text()
    assert re.search(r"\|\s*10\s*\|\s*a caption or triples backend", readme)  # the documented meaning (exit-code table)


def test_every_exit_code_means_one_thing() -> None:
    """Each error class that sets ``exit_code`` sets its own number (subclasses inherit theirs)."""
    import ast

    declared: dict[int, list[str]] = {}
    for path in REPO.rglob("*.py"):
        if any(part.startswith(".") or part in ("tests", "build") for part in path.relative_to(REPO).parts):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                for stmt in node.body:
                    if isinstance(stmt, ast.Assign) and [getattr(t, "id", None) for t in stmt.targets] == ["exit_code"]:
                        if isinstance(stmt.value, ast.Constant):
                            declared.setdefault(stmt.value.value, []).append(f"{path.relative_to(REPO)}:{node.name}")
    assert declared[10] == ["pipeline/errors.py:BackendError"] and 5 in declared and 6 in declared
    assert {code: where for code, where in declared.items() if len(where) > 1} == {}


def test_a_negative_seed_is_a_one_line_config_error(toy_project: Path, tmp_path: Path) -> None:
    # seeds feed NumPy's SeedSequence, which refuses negative integers from deep inside its C code
    proc = run_cli(["train", "--method", "hyp", "--seed", "-1"], toy_project)
    assert proc.returncode == 2 and proc.stderr.strip() == (
        "error: --seed must be >= 0, got -1 (it seeds NumPy's SeedSequence and torch, which take non-negative integers)"
    ), proc.stderr
    from evaluation.learned_policy import plan_run_evaluation
    from pipeline.errors import ConfigError

    with pytest.raises(ConfigError, match="--policy-seed must be >= 0, got -3"):
        plan_run_evaluation(tmp_path / "no-run", policy_seed=-3)


def test_report_no_store_still_finds_runs_by_id(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`report RUN-ID --no-store`: the store names the runs (ids and prefixes), only its entries are left unread."""
    import reporting

    from pipeline.config import StoreSettings
    from pipeline.store import open_store

    store = tmp_path / "artifacts"
    open_store(StoreSettings(), tmp_path, store).backend.ensure()
    for run_id in ("hyp-9b25e42d2eda", "none-9c04cc6240df"):
        (store / "runs" / run_id).mkdir(parents=True)
        (store / "runs" / run_id / "run.json").write_text("{}")
    seen: list = []
    monkeypatch.setattr(reporting, "write_report", lambda paths, out, store=None, **kw: seen.append((paths, store)) or out / "REPORT.md")
    monkeypatch.chdir(tmp_path)
    cases = {  # RUNS as given -> the run folders reported
        ("hyp-9b25e42d2eda", "none-9c04"): ["hyp-9b25e42d2eda", "none-9c04cc6240df"],  # an id, a prefix
        (str(store / "runs" / "hyp-9b25e42d2eda"),): ["hyp-9b25e42d2eda"],  # a folder
    }
    for args, expected in cases.items():
        res = CliRunner().invoke(app, ["--artifacts", str(store), "report", *args, "--no-store", "--out", str(tmp_path / "r")])
        assert res.exit_code == 0, res.output
        paths, used = seen.pop()
        assert [p.name for p in paths] == expected
        assert used is None  # --no-store: the report reads no entries
