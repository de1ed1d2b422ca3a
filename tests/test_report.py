"""The study report: numbers from known result tables, figures, HTML, errors, and the CLI command.

Synthetic run directories (run.json + results.parquet written by the
trainer's own ResultsTable, predictions.parquet by PredictionsTable, online
episodes by OnlineResults.write, a hyp checkpoint with a real ClusterMemory)
hold chosen SR numbers for 3 methods x 2 seeds; every Table I cell of
REPORT.md is checked against means and stds computed here independently.
"""

from __future__ import annotations

import json
import math
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from tests.conftest import cli_env, run_cli

SCENES = ("A", "B", "C")
SEEDS = (0, 1)
METHODS = ("joint", "none", "hyp")
LABELS = {"joint": "Joint NoMaD (upper bound)", "none": "NoMaD-CL (No Replay)", "hyp": "HyperDCM-Hyp (Poincaré, Ours)"}

# SR % after stage s (1-based) on eval scene e, seed 0; seed 1 adds DELTA[m] * s to every cell.
BASE: dict[str, dict[int, dict[str, float]]] = {
    "joint": {1: {"A": 60.0}, 2: {"A": 58.0, "B": 62.0}, 3: {"A": 57.0, "B": 60.0, "C": 63.0}},
    "none": {1: {"A": 70.0}, 2: {"A": 30.0, "B": 72.0}, 3: {"A": 20.0, "B": 35.0, "C": 71.0}},
    "hyp": {1: {"A": 66.0}, 2: {"A": 55.0, "B": 66.0}, 3: {"A": 50.0, "B": 58.0, "C": 65.0}},
}
DELTA = {"joint": 1.0, "none": 4.0, "hyp": -1.5}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def sr(method: str, seed: int, stage: int, scene: str) -> float:
    return BASE[method][stage][scene] + DELTA[method] * stage * seed


def _spec(method: str, seed: int, inputs: dict[str, list[str]]) -> Any:
    from training.run_dir import RunSpec

    return RunSpec(
        method=method,
        scenes=SCENES,
        preset="cpu",
        seed=seed,
        policy={"lr": 0.003, "batch_size": 32},
        train={"epochs_per_scene": 2, "eval_cases": 96, "success_delta": 2.0, "success_fraction": 0.9},
        method_config={"tau": 0.5} if method == "hyp" else {},
        inputs=inputs,
    )


def _write_run(root: Path, method: str, seed: int, inputs: dict[str, list[str]], stages: int = 3) -> Path:
    from training.predictions import PredictionsTable
    from training.results import ResultsTable
    from training.run_dir import RunDir, write_json_atomic

    spec = _spec(method, seed, inputs)
    run = RunDir(root / spec.run_id)
    run.checkpoints.mkdir(parents=True)
    write_json_atomic(run.spec_path, {"run_id": spec.run_id, "spec": spec.to_dict()})
    results = ResultsTable(run.results_parquet, run.results_json)
    preds = PredictionsTable(run.predictions_parquet)
    rng = np.random.default_rng(seed)
    for s in range(1, stages + 1):
        rows, prows = [], []
        for e in SCENES[:s]:
            rows.append(
                {
                    "run_id": spec.run_id, "method": method, "seed": seed, "preset": "cpu", "stage": s,
                    "stage_scene": SCENES[s - 1], "eval_scene": e, "sr": sr(method, seed, s, e),
                    "gc_waypoint_cos": 0.9 - 0.01 * s, "gc_trajectory_cos": 0.9, "gc_action_mse": 1.0,
                    "uc_waypoint_cos": 0.8, "uc_action_mse": 2.0, "dist_mse": 3.0, "n_cases": 96,
                    "success_delta": 2.0, "train_loss": 0.1, "train_diffusion_loss": 0.1, "train_extra_loss": 0.0,
                    "stage_seconds": 10.0 * (s if method == "joint" else 1), "stage_steps": 100 * (s if method == "joint" else 1),
                    "hook_seconds": 0.1, "eval_seconds": 0.5, "memory_size": 0,
                }
            )  # fmt: skip
            for k in range(4):
                truth = np.cumsum(np.c_[np.ones(8), 0.1 * k * np.ones(8)], axis=0)
                prows.append(
                    {
                        "run_id": spec.run_id, "method": method, "seed": seed, "stage": s, "stage_scene": SCENES[s - 1],
                        "eval_scene": e, "case": k, "anchor": k, "goal": k + 5, "distance": 5,
                        "truth": truth.reshape(-1).tolist(),
                        "goal_conditioned": (truth + rng.normal(0, 0.2, truth.shape)).reshape(-1).tolist(),
                        "unconditional": (truth + rng.normal(0, 0.5, truth.shape)).reshape(-1).tolist(),
                    }
                )  # fmt: skip
        results.add_stage(rows)
        preds.add_stage(s, prows)
    return run.path


def _write_online(run: Path, method: str, seed: int) -> None:
    from evaluation.online import OnlineResults

    rows = []
    for e in range(10):
        ok = e < (6 if method == "hyp" else 4) + seed
        rows.append(
            {
                "method": run.name, "scene": SCENES[e % 3], "episode": e, "success": ok, "spl": 0.8 if ok else 0.0,
                "path_length": 10.0, "shortest_path": 8.0, "collisions": 1 if method == "none" else 0,
                "steps": 40, "max_steps": 100, "final_distance": 0.5 if ok else 3.0, "start_distance": 8.0,
                "subgoals": 3, "subgoals_reached": 3 if ok else 1,
            }
        )  # fmt: skip
    OnlineResults(rows=rows, config={"engine": {}}).write(run / "online")


def _write_memory_checkpoint(run: Path) -> None:
    import torch

    from continual.cluster_memory import ClusterMemory
    from training.sample_records import SAMPLE_DTYPE

    rng = np.random.default_rng(0)
    mem = ClusterMemory(max_clusters=3, capacity=8, tau=0.3, geometry="poincare")
    centres = np.array([[0.5, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 0.0, 0.5, 0.0]])
    xs = np.concatenate([c + rng.normal(0, 0.02, (6, 4)) for c in centres])
    refs = np.zeros(len(xs), dtype=SAMPLE_DTYPE)
    refs["scene"] = np.repeat([0, 1, 2], 6)
    mem.insert_many(xs, refs)
    state = {"format": 1, "method": {"memory": mem.state_dict()}, "position": {"stage": 2, "stage_done": True, "epoch": 0}}
    torch.save(state, run / "checkpoints" / "stage-03-C.pt")


def _write_embeddings(store: Any) -> dict[str, list[str]]:
    """One embed + project entry per scene, each chained to a (manifest-only) decode key."""
    from schemas.embeddings import BALL, EMBEDDINGS, vector_array

    rng = np.random.default_rng(1)
    keys: dict[str, list[str]] = {}
    for k, scene in enumerate(SCENES):
        n = 30
        z = rng.normal(0, 0.1, (n, 8)) + np.eye(8)[k]
        ball = np.tanh(np.linalg.norm(z, axis=1, keepdims=True)) * z / np.linalg.norm(z, axis=1, keepdims=True)
        refs = {"scene": [scene] * n, "recording": [f"{scene}.mcap"] * n, "trajectory": [0] * n, "frame": list(range(n))}
        empty = [i == 0 for i in range(n)]
        ekey, pkey = f"{k:02d}" + "e" * 62, f"{k:02d}" + "b" * 62
        tables = {
            ("embed", ekey, EMBEDDINGS): {**refs, "z": vector_array(z), "empty": empty, "num_nodes": [3] * n, "num_edges": [2] * n},
            ("project", pkey, BALL): {
                **refs, "z": vector_array(z), "ball": vector_array(ball), "ball_norm": np.linalg.norm(ball, axis=1),
                "radius": np.ones(n), "clipped": [False] * n, "empty": empty,
            },
        }  # fmt: skip
        for (stage, key, schema), cols in tables.items():
            staging = store.new_staging(key)
            writer = store.open_writer(staging, schema, {"stage": stage, "key": key})
            writer.write(pa.table(cols), stage)
            inputs = {"graph": "f" * 64} if stage == "embed" else {"embed": ekey}
            config = {"curvature": 1.0} if stage == "project" else {}
            store.commit(staging, writer, {"key": key, "stage": stage, "config": config, "inputs": inputs, "unit": {"scene": scene}})
        keys[scene] = [f"{k:02d}" + "d" * 62, pkey]
    return keys


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from pipeline.store import ArtifactStore

    base = tmp_path_factory.mktemp("study")
    store = ArtifactStore(base / "store")
    emb_keys = _write_embeddings(store)
    runs_root = store.workdir("runs")
    runs: dict[tuple[str, int], Path] = {}
    for m in METHODS:
        for seed in SEEDS:
            inputs = emb_keys if m == "hyp" else {s: [v[0]] for s, v in emb_keys.items()}
            runs[m, seed] = _write_run(runs_root, m, seed, inputs)
    for m in ("none", "hyp"):
        for seed in SEEDS:
            _write_online(runs[m, seed], m, seed)
    _write_memory_checkpoint(runs["hyp", 0])
    partial = _write_run(base / "partial", "none", 5, {s: [v[0]] for s, v in emb_keys.items()}, stages=1)
    out = base / "report"
    from reporting import write_report

    md = write_report([*runs.values(), partial], out, store=store, provenance={"command": "pytest demo", "total_seconds": 12.5})
    return {"base": base, "store": store, "runs": runs, "partial": partial, "out": out, "md": md, "text": md.read_text()}


def _table_rows(text: str, heading: str) -> list[list[str]]:
    """The first Markdown table after ``heading``: its rows (header first) as stripped cells."""
    section = text.split(heading, 1)[1]
    lines = [ln for ln in section.splitlines()]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        cells = [c.strip().replace("\\~", "~") for c in re.split(r"(?<!\\)\|", ln.strip().strip("|"))]
        if not set("".join(cells)) <= set(":-"):
            rows.append(cells)
    return rows


def _expected(method: str) -> tuple[list[tuple[float, float]], tuple[float, float]]:
    """(mean, std) of SR(1~X) per stage and of Drop, computed directly from BASE/DELTA."""
    per_seed = []
    for seed in SEEDS:
        seen = [statistics.mean(sr(method, seed, s, e) for e in SCENES[:s]) for s in (1, 2, 3)]
        per_seed.append(seen + [seen[0] - seen[-1]])
    cols = list(zip(*per_seed))
    stats = [(statistics.mean(c), statistics.stdev(c)) for c in cols]
    return stats[:3], stats[3]


def _unbold(cell: str) -> tuple[str, bool]:
    return (cell[2:-2], True) if cell.startswith("**") and cell.endswith("**") else (cell, False)


def test_table_one_numbers_and_no_bold_from_two_seeds(study: dict[str, Any]) -> None:
    rows = _table_rows(study["text"], "## Table I analog")
    header, body = rows[0], rows[1:]
    assert header[:6] == ["Method", "id", "n", "1~A", "1~B", "1~C"] and header[6] == "Drop ↓"
    assert [r[0] for r in body] == [LABELS[m] for m in METHODS]  # the paper's order and labels
    expect = {m: _expected(m) for m in METHODS}
    for row in body:
        m = row[1].strip("`")
        assert row[2] == "2"
        srs, drop = expect[m]
        for k, (mean, std) in enumerate([*srs, drop]):
            text, bold = _unbold(row[3 + k])
            assert text == f"{mean:.1f} ± {std:.1f}", (m, k, text)
            assert not bold  # two paired seeds cannot separate a best (tests/test_report_stats.py has the rule)
    paper_drop = {"joint": "6.3", "none": "43.3", "hyp": "28.5"}
    assert {r[1].strip("`"): r[-1] for r in body} == paper_drop
    # hyp forgets least: 66 - 57.67 = 8.3 (seed 0) and 64.5 - 53.17 = 11.3 (seed 1); none 28 and 20
    assert _unbold(next(r for r in body if r[1] == "`hyp`")[6]) == ("9.8 ± 2.1", False)
    note = study["text"].split("## Table I analog", 1)[1].split("| Method (paper)", 1)[0].replace("\\~", "~")
    assert "Not separated, so no bold: 1~A, 1~B, 1~C, Drop (fewer than 5 paired seeds: cannot be decided)" in note


def test_paper_numbers_match_the_tex_table() -> None:
    from reporting.paper import PAPER_METHODS, PAPER_TABLE_I, PAPER_TABLE_II

    # the transcription checked against the paper's LaTeX source, where a developer has it
    tex = Path(os.environ.get("HYPERDCM_PAPER_TEX", "HyperDCM.tex"))
    if not tex.is_file():
        pytest.skip("the paper's LaTeX source is not here: set HYPERDCM_PAPER_TEX to its path to check reporting/paper.py against it")
    text = tex.read_text()
    table1 = text.split(r"\label{tab:performance_comparison}")[0].rsplit(r"\begin{tabular}", 1)[1]
    table2 = text.split(r"\label{tab:habitat_metrics}")[0].rsplit(r"\begin{tabular}", 1)[1]

    def numbers(table: str, label_start: str) -> list[float]:
        line = next(ln for ln in table.splitlines() if ln.strip().startswith(label_start))
        return [float(x) for x in re.findall(r"\d+\.\d+", line)]

    starts = {"joint": "Joint", "none": "NoMaD-CL (No", "ewc": "NoMaD-CL + EWC", "si": "NoMaD-CL + SI", "lwf": "NoMaD-CL + LwF",
              "tiny-er": "NoMaD-CL + TinyER", "visfeat": "HyperDCM-VisFeat", "euc": "HyperDCM-Euc", "hyp": "HyperDCM-Hyp"}  # fmt: skip
    for m in PAPER_METHODS:
        assert numbers(table1, starts[m.method]) == list(PAPER_TABLE_I[m.method]), m.method
        if m.method in PAPER_TABLE_II:
            assert numbers(table2, starts[m.method]) == list(PAPER_TABLE_II[m.method]), m.method


def test_summary_paragraph_names_the_best_and_leaves_it_undecided(study: dict[str, Any]) -> None:
    para = study["text"].split("## Summary", 1)[1].strip().split("\n\n")[0].replace("\\~", "~")
    assert "Best mean Drop: HyperDCM-Hyp (`hyp`) (9.8 ± 2.1); against the runner-up NoMaD-CL (`none`) (24.0 ± 5.7)" in para
    assert "Best mean final SR: HyperDCM-Hyp (`hyp`)" in para
    # two seeds: every comparison, none against joint included, is undecided and quotes no difference
    assert para.count("cannot be decided") == 3 + 3 + 1 and "95% CI" not in para
    assert "NoMaD-CL (`none`) against Joint NoMaD (`joint`) on Drop" in para


def test_one_seed_summary_says_spread_is_unknown(study: dict[str, Any], tmp_path: Path) -> None:
    from reporting.collect import load_study
    from reporting.summary import summary_paragraph
    from reporting.tables import table_forgetting, table_one

    runs = study["runs"]
    s = load_study([runs["none", 0], runs["hyp", 0]])
    para = summary_paragraph(s, table_one(s), table_forgetting(s))
    assert "Best mean Drop: HyperDCM-Hyp (`hyp`) (8.3)" in para
    assert "with 1 paired seed: cannot be decided" in para and "95% CI" not in para


def test_table_two_from_online_results_and_runs_without(study: dict[str, Any]) -> None:
    text = study["text"]
    rows = _table_rows(text, "## Table II analog")
    header, body = rows[0], rows[1:]
    assert header[3:6] == ["SR % ↑", "SPL % ↑", "Collisions/m ↓"]
    got = {r[1].strip("`"): r for r in body}
    assert set(got) == {"none", "hyp"}
    # hyp: successes 6 and 7 of 10 -> 60, 70 -> 65.0 ± 7.1; none: 40, 50 -> 45.0 ± 7.1
    assert _unbold(got["hyp"][3]) == ("65.0 ± 7.1", False)  # two seeds: no bold
    assert _unbold(got["none"][3]) == ("45.0 ± 7.1", False)
    assert _unbold(got["none"][5]) == ("0.10 ± 0.00", False)  # 10 collisions / 100 m
    assert got["hyp"][6] == "20"  # episodes of both seeds
    assert got["hyp"][-3:] == ["56.0", "48.3", "0.17"]  # the paper's Table II beside ours
    # hyp paired with none on closed-loop SR: 60 - 40 and 70 - 50, two seeds (sign test 2 / 2^2): undecided
    paired = _table_rows(text, "## Paired comparisons")
    row = next(r for r in paired if r[1] == "`none`" and r[2].startswith("closed-loop SR %"))
    assert row[3:] == ["2", "+20.0", "[+20.0, +20.0]", "0.5", "cannot be decided (needs at least 5 paired seeds)"]
    section = text.split("## Table II analog", 1)[1].split("## Figures", 1)[0]
    for seed in SEEDS:
        assert study["runs"]["joint", seed].name in section  # listed as having no online results


FIGURES = ["forgetting", "sr_seen", "gc_cosine", "training_cost", "embeddings", "waypoints", "memory"]
SVG_NS = "{http://www.w3.org/2000/svg}"
#: an axis label that every figure shows, with its unit
UNIT_LABELS = {
    "forgetting": "SR (%)",
    "sr_seen": "SR(1~X) (%), mean over scenes seen",
    "gc_cosine": "GC waypoint cosine similarity (-1 to 1)",
    "training_cost": "training time in the stage (s)",
    "embeddings": "PC 1 of z (R-GCN embedding units)",
    "waypoints": "forward (waypoint spacings)",
    "memory": "items (count)",
}


def test_figures_are_png_and_svg_and_html_inlines_the_pngs(study: dict[str, Any]) -> None:
    out: Path = study["out"]
    text = study["text"]
    html = (out / "REPORT.html").read_text()
    for n in FIGURES:
        assert (out / "figures" / f"{n}.png").read_bytes()[:8] == PNG_MAGIC, n
        assert (out / "figures" / f"{n}.svg").read_bytes().lstrip().startswith(b"<?xml"), n
        assert not (out / "figures" / f"{n}.pdf").exists()  # not asked for
        assert f"](figures/{n}.png)" in text and f"[SVG](figures/{n}.svg)" in text, n
        assert f'<a href="figures/{n}.svg">SVG</a>' in html, n
    assert html.count('src="data:image/png;base64,') == len(FIGURES)
    assert 'src="figures/' not in html
    assert "<table>" in html and "<strong>" in html
    assert not list(out.glob(".*.tmp")) and not list((out / "figures").glob(".*"))


def _svg_texts(path: Path) -> list[tuple[str, float]]:
    """(text, font size in pt) of every <text> element: matplotlib's SVG user unit is the point."""
    import xml.etree.ElementTree as ET

    out = []
    for el in ET.parse(path).getroot().iter(f"{SVG_NS}text"):
        size = re.search(r"font[^;]*?([\d.]+)px", el.get("style", ""))
        assert size, el.attrib
        out.append(("".join(el.itertext()), float(size.group(1))))
    return out


def test_svg_figures_keep_text_with_units_at_readable_sizes_at_text_width(study: dict[str, Any]) -> None:
    import xml.etree.ElementTree as ET

    from reporting.style import MIN_FONT_PT, TEXT_WIDTH_IN

    for n in FIGURES:
        path = study["out"] / "figures" / f"{n}.svg"
        root = ET.parse(path).getroot()
        width_pt = float(root.get("width", "0").removesuffix("pt"))
        assert 0 < width_pt <= TEXT_WIDTH_IN * 72 + 1, (n, width_pt)  # printed at text width: fonts as set
        texts = _svg_texts(path)
        assert UNIT_LABELS[n] in [t for t, _ in texts], (n, sorted({t for t, _ in texts})[:40])
        small = [(t, pt) for t, pt in texts if pt < MIN_FONT_PT]
        assert not small, (n, small)


def test_every_axis_label_names_its_unit(study: dict[str, Any]) -> None:
    for n, drawn in _drawn(study).items():
        labels = [lab for ax in drawn.fig.axes for lab in (ax.get_xlabel(), ax.get_ylabel()) if lab]
        assert any(ax.get_xlabel() for ax in drawn.fig.axes) and any(ax.get_ylabel() for ax in drawn.fig.axes), n
        assert all(re.search(r"\(.+\)", lab) for lab in labels), (n, labels)
        _close(drawn)


def _drawn(study: dict[str, Any]) -> dict[str, Any]:
    from reporting import figures as F
    from reporting.collect import load_run, load_study, memory_summary
    from reporting.embeddings import load_embeddings

    s = load_study(list(study["runs"].values()))
    hyp = load_run(study["runs"]["hyp", 0])
    summary, _ = memory_summary(hyp)
    group = next(g for g in s.groups if g.method == "hyp")
    return {
        "forgetting": F.forgetting_curves(s),
        "sr_seen": F.sr_seen_curves(s),
        "gc_cosine": F.gc_cosine(s),
        "training_cost": F.training_cost(s),
        "embeddings": F.embedding_map(load_embeddings(study["store"], s)),
        "waypoints": F.waypoints(s),
        "memory": F.memory_composition([(group, hyp, summary)], s.scenes),
    }


def _close(drawn: Any) -> None:
    import matplotlib.pyplot as plt

    plt.close(drawn.fig)


def _wcag_contrast(hex_a: str, hex_b: str) -> float:
    """WCAG 2.1 contrast ratio (L1 + 0.05) / (L2 + 0.05) of two sRGB colours."""

    def luminance(h: str) -> float:
        def lin(c: float) -> float:
            return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

        r, g, b = (lin(int(h.lstrip("#")[i : i + 2], 16) / 255) for i in (0, 2, 4))
        return 0.2126 * r + 0.7152 * g + 0.0722 * b

    hi, lo = sorted((luminance(hex_a), luminance(hex_b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def test_palette_is_visible_on_white_and_the_figures_use_it(study: dict[str, Any]) -> None:
    from matplotlib.colors import to_hex

    from reporting.style import MIN_CONTRAST, PALETTE

    assert MIN_CONTRAST >= 3.0  # WCAG 2.1 SC 1.4.11 (graphical objects)
    assert len(set(PALETTE)) == len(PALETTE) >= 5
    for c in PALETTE:
        assert _wcag_contrast(c, "#FFFFFF") >= MIN_CONTRAST, c
    assert _wcag_contrast("#F0E442", "#FFFFFF") < MIN_CONTRAST  # Okabe-Ito's yellow, rightly left out
    drawn = _drawn(study)
    for n, d in drawn.items():  # every line, bar, band and point drawn takes its colour from the palette
        axes = d.fig.axes
        used = {to_hex(line.get_color()) for ax in axes for line in ax.get_lines()}
        used |= {to_hex(p.get_facecolor()) for ax in axes for p in ax.patches if p.get_fill()}
        used |= {to_hex(c.get_facecolor()[0]) for ax in axes for c in ax.collections if len(c.get_facecolor())}
        assert used and {u.upper() for u in used} <= set(PALETTE), (n, used)
    for d in drawn.values():
        _close(d)


def test_titles_overlap_nothing_and_nothing_is_cut_off(study: dict[str, Any]) -> None:
    drawn = _drawn(study)
    for n, d in drawn.items():
        fig = d.fig
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        boxes = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
        # everything an axes draws: its title, tick labels and axis labels (ticks out of view are not drawn)
        boxes += [ax.get_tightbbox(renderer) for ax in fig.axes if ax.axison]
        if n == "waypoints":
            assert fig._suptitle is not None and len([ax for ax in fig.axes if ax.get_title()]) == len(SCENES)
        if fig._suptitle is not None:
            sup = fig._suptitle.get_window_extent(renderer)
            assert not any(sup.overlaps(b) for b in boxes), n
        titles = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
        assert not any(a.overlaps(b) for i, a in enumerate(titles) for b in titles[i + 1 :]), n
        page = fig.bbox.padded(1.0)  # nothing cut off at the figure's edge
        assert all(page.x0 <= b.x0 and b.x1 <= page.x1 and page.y0 <= b.y0 and b.y1 <= page.y1 for b in boxes), n
        _close(d)


def test_figure_formats_pdf_and_stale_svgs_go(study: dict[str, Any], tmp_path: Path) -> None:
    import shutil

    from reporting import write_report

    out = tmp_path / "rep"
    shutil.copytree(study["out"], out)
    runs = study["runs"]
    write_report(list(runs.values()), out, store=study["store"], figure_formats=("png", "pdf"))
    for n in FIGURES:
        assert (out / "figures" / f"{n}.pdf").read_bytes()[:5] == b"%PDF-", n
        assert (out / "figures" / f"{n}.png").exists() and not (out / "figures" / f"{n}.svg").exists(), n
    assert "[PDF](figures/forgetting.pdf)" in (out / "REPORT.md").read_text()


def test_incomplete_runs_and_provenance_are_listed(study: dict[str, Any]) -> None:
    text = study["text"]
    incomplete = text.split("## Incomplete runs", 1)[1].split("## Provenance", 1)[0]
    assert study["partial"].name in incomplete and "1/3" in incomplete
    prov = text.split("## Provenance", 1)[1]
    assert "pytest demo" in prov and "12.5" in prov
    assert "numpy" in prov and "cpu_count" in prov
    # wall time of a hyp run: 3 stages x (10 s training + 0.5 s eval)
    row = next(ln for ln in prov.splitlines() if study["runs"]["hyp", 0].name in ln and ln.startswith("|"))
    assert "| 31.5 |" in row
    assert '"success_delta": 2.0' in prov and '"epochs_per_scene": 2' in prov


def test_rerun_overwrites_and_drops_stale_figures(study: dict[str, Any], tmp_path: Path) -> None:
    import shutil

    from reporting import write_report

    out = tmp_path / "rep"
    shutil.copytree(study["out"], out)
    runs = study["runs"]
    md = write_report([runs["none", 0], runs["hyp", 0]], out)  # no store: no embedding map
    text = md.read_text()
    assert "no artifact store was given" in text
    assert not (out / "figures" / "embeddings.png").exists() and not (out / "figures" / "embeddings.svg").exists()
    assert "| `none` | 1 |" in text  # one seed now: mean only, no std
    row = next(r for r in _table_rows(text, "## Table I analog")[1:] if r[1] == "`none`")
    assert _unbold(row[3])[0] == "70.0"


def test_invalid_inputs_are_errors(study: dict[str, Any], tmp_path: Path) -> None:
    from reporting import ReportError, write_report
    from training.run_dir import write_json_atomic

    runs = study["runs"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match="not a training run directory"):
        write_report([tmp_path / "empty"], tmp_path / "o1")
    with pytest.raises(ReportError, match="no such directory"):
        write_report([tmp_path / "missing"], tmp_path / "o1")
    with pytest.raises(ReportError, match="no run has finished all 3 stages"):
        write_report([study["partial"]], tmp_path / "o1")
    assert not (tmp_path / "o1" / "REPORT.md").exists()
    # a run trained in another scene order cannot share the table
    other = tmp_path / "runs" / "none-reordered"
    __import__("shutil").copytree(runs["none", 0], other)
    spec = json.loads((runs["none", 0] / "run.json").read_text())
    spec["spec"]["scenes"] = ["B", "A", "C"]
    write_json_atomic(other / "run.json", spec)
    # its results as a run trained in that order writes them: stage 1 trains and evaluates B
    import pyarrow as pa
    import pyarrow.parquet as pq

    swap = {"A": "B", "B": "A", "C": "C"}
    table = pq.read_table(other / "results.parquet")
    rows = [{**r, "stage_scene": swap[r["stage_scene"]], "eval_scene": swap[r["eval_scene"]]} for r in table.to_pylist()]
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), other / "results.parquet")
    with pytest.raises(ReportError, match=r"different scene orders.*B,A,C: none-reordered"):
        write_report([runs["none", 0], other], tmp_path / "o2")
    # ... but one that never finished a stage (refused before its first, say) is only listed as incomplete
    stopped = tmp_path / "runs" / "none-stopped"
    stopped.mkdir(parents=True)
    write_json_atomic(stopped / "run.json", spec)
    md = write_report([runs["none", 0], stopped], tmp_path / "o2b")
    assert "none-stopped" in md.read_text()
    # the same method, settings and seed twice
    dup = tmp_path / "runs" / "dup"
    shutil_copy = __import__("shutil").copytree
    shutil_copy(runs["none", 0], dup)
    with pytest.raises(ReportError, match="same method, settings and seed 0"):
        write_report([runs["none", 0], dup], tmp_path / "o3")


def test_variants_of_one_method_are_kept_apart(study: dict[str, Any], tmp_path: Path) -> None:
    from reporting.collect import load_study

    runs = study["runs"]
    variant = tmp_path / "none-lr"
    __import__("shutil").copytree(runs["none", 1], variant)
    spec = json.loads((variant / "run.json").read_text())
    spec["spec"]["policy"]["lr"] = 0.01
    (variant / "run.json").write_text(json.dumps(spec))
    s = load_study([runs["none", 0], variant])
    assert sorted(g.variant for g in s.groups) == ["policy.lr=0.003", "policy.lr=0.01"]


def test_memory_figure_from_a_real_cluster_memory(study: dict[str, Any]) -> None:
    from reporting.collect import load_run, memory_summary

    summary, note = memory_summary(load_run(study["runs"]["hyp", 0]))
    assert note is None and summary is not None
    assert summary["size"] == 18 and {tuple(c["scenes"]) for c in summary["clusters"]} == {("A",), ("B",), ("C",)}
    assert "Replay memory after the last stage" in study["text"]
    section = study["text"].split("### Replay memory composition", 1)[1].split("##", 1)[0]
    assert study["runs"]["hyp", 0].name in section  # the run drawn is named


def test_tangent_pca_disk_keeps_distances_from_the_karcher_mean_of_planar_points() -> None:
    """For points already in a 2-D disk the map is an isometry: d_H to the mean survives."""
    from hyperbolic import PoincareBall
    from hyperbolic.maps import tangent_pca_disk

    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.3, (40, 2))
    x = x / (1 + np.linalg.norm(x, axis=1, keepdims=True))
    for c in (1.0, 2.0):
        xc = x / np.sqrt(c)
        xy, mu = tangent_pca_disk(xc, c)
        ball = PoincareBall(c)
        before = ball.dist(xc, mu[None]).numpy()
        after = ball.dist(xy, np.zeros((1, 2))).numpy()
        np.testing.assert_allclose(after, before, rtol=1e-9, atol=1e-12)


def test_cli_report_command(study: dict[str, Any], tmp_path: Path) -> None:
    runs = study["runs"]
    out = tmp_path / "cli-report"
    args = ["report", *(str(p) for p in runs.values()), "--out", str(out), "--figure-format", "svg,pdf"]
    proc = run_cli(args, tmp_path, check=True)
    assert {p.suffix for p in (out / "figures").glob("embeddings.*")} == {".png", ".svg", ".pdf"}  # PNG always
    bad_format = run_cli([*args[:-1], "png,eps"], tmp_path)
    assert bad_format.returncode == 2 and "eps" in bad_format.stderr
    assert "wrote" in proc.stdout and (out / "REPORT.md").exists() and (out / "REPORT.html").exists()
    text = (out / "REPORT.md").read_text()
    assert "hyperdcm-pipe report" in text  # the command line in the provenance
    # the store is found around the run directories (<store>/runs/<id>): the embedding map is drawn
    assert (out / "figures" / "embeddings.png").read_bytes()[:8] == PNG_MAGIC
    bad = run_cli(["report", str(tmp_path / "nothing-here"), "--out", str(out)], tmp_path)
    assert bad.returncode == 1 and "error:" in bad.stderr and "no such directory" in bad.stderr


def test_help_imports_neither_matplotlib_nor_torch(tmp_path: Path) -> None:
    probe = (
        "import sys, runpy; sys.argv = ['hyperdcm-pipe', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('cli.app', run_name='__main__')\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('matplotlib', 'torch', 'reporting.figures') if m in sys.modules]\n"
        "print('HEAVY', heavy, file=sys.stderr)\n"
    )
    for args in (["--help"], ["report", "--help"]):
        proc = subprocess.run([sys.executable, "-c", probe, *args], cwd=tmp_path, env=cli_env(), capture_output=True, text=True)
        assert "HEAVY []" in proc.stderr, proc.stderr
    assert "report" in proc.stdout or "report" in run_cli(["--help"], tmp_path).stdout


def _seed_floor_cache(study: dict[str, Any], out: Path, scene_sr: dict[str, float], pooled_sr: dict[str, float]) -> None:
    """Known references for the study's joint seed-0 run, written as the report's cache (so nothing is computed)."""
    from evaluation.offline_references import OfflineReferences, ReferenceScore, SceneReferences, fingerprint
    from reporting.collect import load_run

    run = load_run(study["runs"]["joint", 0])
    scores = lambda s: {2.0: {"scene": ReferenceScore(scene_sr[s], 0.5), "all": ReferenceScore(pooled_sr[s], 2.0), "straight": ReferenceScore(1.0, 3.0)}}  # noqa: E731
    refs = OfflineReferences(run.run_id, fingerprint(run.spec), 2.0, 0.9, 96, 0, [SceneReferences(s, 96, scores(s)) for s in SCENES])
    out.mkdir(parents=True, exist_ok=True)
    (out / "offline_references.json").write_text(json.dumps(refs.to_json()))


def _floor_section(study: dict[str, Any], out: Path) -> tuple[str, list[list[str]]]:
    from reporting.collect import load_study
    from reporting.document import Document
    from reporting.offline_floor import floor_blocks, offline_references
    from reporting.render import render_markdown

    runs = load_study([study["runs"][m, s] for m in METHODS for s in SEEDS])
    refs = offline_references(runs, out, None)
    assert not isinstance(refs, str), refs  # read from the cache, not computed
    text = render_markdown(Document("t", floor_blocks(runs, refs)))
    return text, _table_rows(text, "## Offline floor: input-free paths")


def test_offline_floor_cleared(study: dict[str, Any], tmp_path: Path) -> None:
    _seed_floor_cache(study, tmp_path, {"A": 50.0, "B": 55.0, "C": 50.0}, {"A": 10.0, "B": 20.0, "C": 30.0})
    text, rows = _floor_section(study, tmp_path)
    assert rows[0] == ["Scene", "Cases", "Scene mean path", "Pooled mean path", "`joint` final SR"]
    # joint's final SR per scene, mean over its seeds: seed 0 57/60/63, seed 1 adds 3
    assert rows[1:] == [["A", "96", "50.0", "10.0", "58.5"], ["B", "96", "55.0", "20.0", "61.5"], ["C", "96", "50.0", "30.0", "64.5"], ["mean", "", "51.7", "20.0", "61.5"]]
    # spread: stdev of the seeds' scene means 60 and 63
    assert "gets 51.7 % on average over the 3 scenes, the pooled mean path 20.0 %" in text
    assert "final SR is 61.5 % (+9.8 points; spread 2.1, sample std over 2 seeds)" in text
    assert "clears the floor by more than its spread" in text and "does not clear" not in text


def test_offline_floor_not_cleared_and_cache_kept(study: dict[str, Any], tmp_path: Path) -> None:
    _seed_floor_cache(study, tmp_path, {"A": 60.0, "B": 62.0, "C": 62.0}, {"A": 0.0, "B": 1.0, "C": 2.0})
    text, rows = _floor_section(study, tmp_path)
    assert rows[-1] == ["mean", "", "61.3", "1.0", "61.5"]
    assert "final SR is 61.5 % (+0.2 points; spread 2.1" in text
    assert "does not clear the floor by more than its spread, and no run's final SR clears it" in text
    assert "measures little beyond each scene's average motion" in text
    cached = json.loads((tmp_path / "offline_references.json").read_text())
    assert cached["scenes"][0]["scores"]["2"]["scene"]["sr"] == 60.0


def test_offline_floor_stale_cache_and_missing_store_give_a_note(study: dict[str, Any], tmp_path: Path) -> None:
    # the fixture's runs read decode keys the store does not hold: the report says why, it does not fail
    assert "## Offline floor: input-free paths" in study["text"]
    note = study["text"].split("## Offline floor: input-free paths", 1)[1].split("##", 1)[0]
    assert "offline floor not computed: LookupError: scene A" in note
    assert study["text"].index("## Offline floor") > study["text"].index("## Table I analog")
    from reporting.collect import load_study
    from reporting.offline_floor import offline_references

    _seed_floor_cache(study, tmp_path, {s: 1.0 for s in SCENES}, {s: 1.0 for s in SCENES})
    cache = tmp_path / "offline_references.json"
    d = json.loads(cache.read_text())
    cache.write_text(json.dumps({**d, "fingerprint": "0" * 16}))  # the runs changed: computed again (and fails here)
    refs = offline_references(load_study([study["runs"]["joint", 0]]), tmp_path, study["store"])
    assert isinstance(refs, str) and refs.startswith("LookupError")


def test_one_seeds_spread_counts_each_scenes_own_test_cases(monkeypatch: pytest.MonkeyPatch) -> None:
    """std of the mean of k scene SRs = sqrt(sum std_i^2) / k: 96 and 24 cases give 5.7 points (the largest count's 3.6 before)."""
    import reporting.offline_floor as floor
    from reporting.collect import MethodGroup

    monkeypatch.setattr(floor, "final_sr", lambda run: {"A": 50.0, "B": 50.0})
    group = MethodGroup("joint", "", [object()])  # type: ignore[list-item]
    got = floor.group_final(group, ["A", "B"], [96, 24])
    assert got is not None and got.spread == pytest.approx(math.sqrt(0.25 / 96 + 0.25 / 24) * 100 / 2)
    assert round(got.spread, 1) == 5.7 and "24–96 cases per scene" in got.spread_kind
    same = floor.group_final(group, ["A", "B"], [96, 96])
    assert same is not None and same.spread == pytest.approx(100 * math.sqrt(0.25 / 96) / math.sqrt(2))
    assert "with 96 cases per scene" in same.spread_kind


def test_a_seed_without_a_scenes_final_sr_is_said_to_be_left_out_of_the_floor_comparison(monkeypatch: pytest.MonkeyPatch) -> None:
    import reporting.offline_floor as floor
    from reporting.collect import MethodGroup

    finals = iter([{"A": 40.0, "B": 60.0}, {"A": 50.0}, {"A": 44.0, "B": 64.0}])  # seed 1 has no final SR on B
    monkeypatch.setattr(floor, "final_sr", lambda run: next(finals))
    got = floor.group_final(MethodGroup("joint", "", [object()] * 3), ["A", "B"], [96, 96])  # type: ignore[list-item]
    assert got is not None and got.mean == pytest.approx((50.0 + 54.0) / 2)
    assert "sample std over 2 seeds; 1 of 3 seeds left out (a scene without a final SR)" == got.spread_kind
