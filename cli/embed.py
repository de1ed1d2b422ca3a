"""`hyperdcm-pipe embed plot | pretrain`: look at the embeddings, pre-train the R-GCN.

``plot`` reads committed ``project`` (or ``visfeat``) entries of the chosen
scenes and draws, like the paper's Fig. 2, the Euclidean embeddings z beside
their Poincare-ball points, plus the histogram of |ball| per scene:

* Euclidean panel: PCA of z to 2-D.
* Poincare panel: the points are moved by the Mobius translation that sends
  their Karcher mean to the origin (an isometry of the ball), mapped to the
  tangent space at the origin (log map), reduced to 2-D by PCA there and
  mapped back into the 2-D disk of the same curvature (exp map): tangent PCA
  at the Frechet mean, so distances from the centre are the true ones.
* Each panel's title gives the separation of the scenes in its own geometry:
  mean distance between points of different scenes / mean distance between
  points of the same scene (Euclidean on z, d_H on the ball points).

The figure is the report's (:func:`reporting.figures.embedding_map`) with
its |ball| panel. Nothing is built here: missing entries are an error
naming the `run` to do. Torch, geoopt and matplotlib are imported inside
the commands.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

if TYPE_CHECKING:
    from pipeline.config import LoadedConfig

embed_app = typer.Typer(help="Plot the scene embeddings; pre-train the R-GCN.", no_args_is_help=True)

ScenesOpt = Annotated[
    Optional[list[str]],
    typer.Option("--scenes", "--scene", "-s", help="Scenes: A..E (a range in config order), A,C or repeated; default all."),
]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="Override a config value, as for `run`.")]

#: what the Euclidean vectors z of each source are
Z_UNITS = {"project": "R-GCN embedding units", "visfeat": "image-feature units"}


def expand_scenes(items: list[str] | None, runner_config: LoadedConfig) -> list[str] | None:
    """The scenes ``--scenes`` names (ranges as every command reads them), each once; None for all."""
    return list(dict.fromkeys(runner_config.scene_ids(items))) if items else None


def check_writable(out: Path, option: str = "--out") -> None:
    """Stop before any work when ``out`` cannot be written (its folder is a file, read-only, missing on a read-only mount).

    Why first: ``pretrain`` trains for minutes and ``plot`` reads every entry before writing, and a
    failed write at the end would lose that work behind a traceback from torch or matplotlib.
    """
    import os
    import uuid

    from pipeline.errors import ConfigError

    if out.is_dir():
        raise ConfigError(f"{option} {out} is a directory; give a file name")
    folder = next((p for p in out.parents if p.exists()), None)
    if folder is not None and not folder.is_dir():
        raise ConfigError(f"{option} {out}: {folder} is a file, not a folder; choose another path")
    probe = out.parent / f".{out.name}.{uuid.uuid4().hex[:8]}.probe"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
        if out.exists() and not os.access(out, os.W_OK):
            raise PermissionError(13, "Permission denied", str(out))
    except OSError as exc:
        raise ConfigError(
            f"{option} {out}: cannot write there ({exc.strerror or exc}); make {out.parent} a writable folder "
            "(free space if it is full) or choose another path"
        ) from None


def load_points(ctx: typer.Context, source: str, scenes: list[str] | None, overrides: list[str] | None) -> tuple[dict[str, dict[str, Any]], float]:
    """Per scene: z, ball (float32 arrays) of the non-empty frames; and the curvature."""
    import numpy as np

    from pipeline.errors import HyperdcmError, MissingArtifactsError
    from schemas.embeddings import vectors

    session = ctx.obj
    session.overrides = list(overrides or [])
    runner = session.runner()
    wanted = expand_scenes(scenes, runner.config)
    plan = runner.plan(source, wanted)
    nodes = [n for n in plan.nodes if n.stage == source]
    missing = sorted({n.unit.scene for n in nodes if n.entry is None})
    if missing:
        raise MissingArtifactsError(
            f"{source} is not built for scene(s) {', '.join(missing)}; run `hyperdcm-pipe run {source} --scene {','.join(missing)}` first"
        )
    if not nodes:
        raise HyperdcmError("no scenes to plot")
    per: dict[str, dict[str, list]] = {}
    curvature = float(nodes[0].config_dict.get("curvature", 1.0))
    for n in nodes:
        assert n.entry is not None
        t = n.entry.read(["z", "ball", "empty"])
        keep = ~t.column("empty").to_numpy(zero_copy_only=False).astype(bool)
        d = per.setdefault(n.unit.scene, {"z": [], "ball": [], "empty": 0})
        if t.num_rows:
            d["z"].append(vectors(t, "z")[keep])
            d["ball"].append(vectors(t, "ball")[keep])
        d["empty"] += int((~keep).sum())
    out = {}
    for scene, d in per.items():
        if d["z"] and sum(len(a) for a in d["z"]):
            out[scene] = {"z": np.concatenate(d["z"]), "ball": np.concatenate(d["ball"]), "empty": d["empty"]}
    if not out:
        raise HyperdcmError("every frame of the chosen scenes has an empty embedding; nothing to plot")
    return out, curvature


@embed_app.command("plot")
def plot(
    ctx: typer.Context,
    scenes: ScenesOpt = None,
    source: Annotated[str, typer.Option("--source", help="project (scene graphs) or visfeat (image features).")] = "project",
    out: Annotated[Path, typer.Option("--out", "-o", help="Figure to write (.png, .svg or .pdf).")] = Path("embeddings.png"),
    max_points: Annotated[int, typer.Option("--max-points", min=1, help="At most this many frames per scene (random, seeded).")] = 400,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the subsampling.")] = 0,
    set_: SetOpt = None,
) -> None:
    """Euclidean vs Poincare embeddings of SCENES and the |ball| histogram, as a figure (PNG by default)."""
    import numpy as np

    from reporting.embeddings import EmbeddingSet, ScenePoints
    from reporting.figures import embedding_layout, embedding_map, save
    from reporting.style import FIGURE_FORMATS

    if source not in Z_UNITS:
        raise typer.BadParameter("--source must be project or visfeat")
    fmt = out.suffix.lstrip(".").lower() or "png"
    if fmt not in FIGURE_FORMATS:
        raise typer.BadParameter(f"--out {out}: end it in one of .{', .'.join(FIGURE_FORMATS)}")
    check_writable(out)
    data, c = load_points(ctx, source, scenes, set_)
    rng = np.random.default_rng(seed)
    points = {}
    for s, d in data.items():
        idx = np.sort(rng.choice(len(d["z"]), size=min(len(d["z"]), max_points), replace=False))
        points[s] = ScenePoints(s, d["z"][idx].astype(np.float64), d["ball"][idx].astype(np.float64), d["empty"])
    emb = EmbeddingSet(points, c, notes=[])
    layout = embedding_layout(emb)
    written = save(embedding_map(emb, layout, z_units=Z_UNITS[source], norms=True), out.with_suffix(""), formats=(fmt,))
    seps = (layout.separation_euclidean, layout.separation_poincare)
    # the layout holds NaN where the ratio has no value; printed as a number it would pass for a measurement
    if all(np.isfinite(seps)):
        separation = f"separation Euclidean {seps[0]:.3f}, Poincare {seps[1]:.3f}"
    elif len(points) < 2:
        separation = "separation undefined (it compares scenes: plot two or more)"
    else:
        separation = (
            "separation undefined (no two frames of one scene are apart: every scene has one frame, or all its "
            + ("frames share one embedding -- images all alike?)" if source == "visfeat" else "frames share one embedding -- empty scene graphs?)")
        )
    typer.echo(f"wrote {written[0]}: {len(layout.labels)} frames of scenes {','.join(points)}; {separation}")


@embed_app.command("pretrain")
def pretrain_cmd(
    ctx: typer.Context,
    scenes: ScenesOpt = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="Weights file to write.")] = Path("weights/rgcn-distmult.pt"),
    epochs: Annotated[int, typer.Option(min=1)] = 20,
    lr: Annotated[float, typer.Option()] = 0.05,
    negatives: Annotated[int, typer.Option(min=1, help="Corrupted triples per edge.")] = 4,
    seed: Annotated[int, typer.Option()] = 0,
    set_: SetOpt = None,
) -> None:
    """Train the R-GCN by DistMult link prediction on the committed graphs of SCENES and
    write a weights file; the lines to put under [stages.embed] are printed."""
    from pipeline.errors import HyperdcmError, MissingArtifactsError
    from stages.embed.distmult import pretrain, save_weights
    from stages.embed.stage import graph_relations

    check_writable(out)
    session = ctx.obj
    session.overrides = list(set_ or [])
    runner = session.runner()
    wanted = expand_scenes(scenes, runner.config)
    plan = runner.plan("graph", wanted)
    nodes = [n for n in plan.nodes if n.stage == "graph"]
    if not nodes:
        raise HyperdcmError("no scenes to pre-train on: declare [scenes.X] in hyperdcm.toml or pass --scenes")
    missing = sorted({n.unit.scene for n in nodes if n.entry is None})
    if missing:
        raise MissingArtifactsError(f"graph is not built for scene(s) {', '.join(missing)}; run `hyperdcm-pipe run graph --scene {','.join(missing)}` first")
    relations = graph_relations(nodes[0].entry)
    tables = [n.entry.read() for n in nodes if n.entry is not None]
    cfg, _ = runner.stage_config("embed")
    cfg = cfg.model_copy(update={"weights_path": None, "weights_sha256": None})
    payload = pretrain(tables, relations, cfg, epochs=epochs, lr=lr, negatives=negatives, seed=seed, log=typer.echo)
    payload["train"]["scenes"] = sorted({n.unit.scene for n in nodes})
    last = payload["train"]["history"][-1]
    if last["pos_beats_neg"] < 0.6:
        typer.echo(
            f"warning: positives outscore negatives only {last['pos_beats_neg']:.0%} of the time at the end; with "
            "activation = 'relu' a large lr can kill every hidden unit: try --lr 0.01 or --set embed.activation=leaky_relu",
            err=True,
        )
    sha = save_weights(payload, out)
    typer.echo(f"wrote {out}; to use it, put under [stages.embed]:\nweights_path = \"{out.resolve()}\"\nweights_sha256 = \"{sha}\"")
