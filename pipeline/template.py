"""The hyperdcm.toml that `hyperdcm-pipe init` writes."""

from __future__ import annotations

import json

from pipeline.registry import StageRegistry

DEMO_SCENES = ("A", "B", "C", "D", "E")

# Written (not commented) in a project for real recordings: settings whose default suits the simulator.
REAL_DATA_TABLES: dict[tuple[str, str], tuple[str, dict[str, object]]] = {
    ("caption", "heuristic"): (
        "The offline captioner names no objects in real images (colour regions only, never the simulator's "
        "palette; footage = \"auto\" with a palette of your own names yours). For scene graphs of real objects "
        "set [stages.caption] backend = \"transformers\" or \"openai\".",
        {"footage": "other"},
    ),
}
DEMO_DATA = "data/sim"


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(v)  # strings and lists of scalars read back as TOML


def project_template(demo: bool, registry: StageRegistry, demo_data: str = DEMO_DATA) -> str:
    """The commented hyperdcm.toml `init` writes; ``demo``: scenes A..E reading ``demo_data/<scene>/*.mcap``."""
    lines = [
        "# hyperdcm-pipe project. `hyperdcm-pipe config show` prints it resolved, defaults included.",
        "[project]",
        f'name = "{"hyperdcm-demo" if demo else "my-study"}"',
        "",
        "[store]",
        '# Shared between runs and machines; `--artifacts DIR` or HYPERDCM_ARTIFACTS override it.',
        '# Or an object store: path = "s3://bucket/prefix" (pip install "hyperdcm-pipe[s3]"), with',
        '# s3_endpoint = "http://host:9000" for an S3-compatible server (or HYPERDCM_S3_ENDPOINT).',
        'path = "artifacts"',
        '# "flock" for local disks; "soft" (lock directories with a heartbeat) on NFS and the like.',
        'lock = "flock"',
        "",
        "# Scenes are trained in the order given on the command line (default: as listed here).",
        "# Recordings: MCAP, ROS 1 .bag, ROS 2 .db3, RECON .hdf5 files or NoMaD processed folders; globs expand.",
    ]
    if demo:
        for s in DEMO_SCENES:
            lines += [f"[scenes.{s}]", f'recordings = ["{demo_data}/{s}/*.mcap"]', ""]
    else:
        lines += [
            "[scenes.A]",
            'recordings = ["data/A/*.mcap"]',
            "# Settings for this scene's recordings only, over [stages.*] (they enter only their entries' keys):",
            "# [scenes.A.stages.decode]",
            '# pose_frame = "optical"          # poses from visual SLAM: camera optical frame (z forward, y down)',
            "# And for the recordings a glob matches (path as listed, or file name), applied in order:",
            "# [[scenes.A.per_recording]]",
            '# match = "stereo_*.bag"',
            '# stages.decode.image_topic = "/camera/fisheye1/image_raw"',
            '# stages.decode.pose_topic = "/camera/odom/sample"',
            "",
            "[scenes.B]",
            'recordings = ["data/B/*.mcap"]',
            "",
        ]
    lines.append("# Stage settings, shown at their defaults; `hyperdcm-pipe config show` lists those of the selected backends.")
    for name in registry.names:
        model = registry.stage(name).config_model
        lines.append(f"[stages.{name}]")
        nested = []
        for field, info in model.model_fields.items():
            default = info.get_default(call_default_factory=True)
            if hasattr(default, "model_dump"):
                nested.append(field)
            elif default is None:
                lines.append(f"# {field} =   (unset)")
            elif isinstance(default, (bool, int, float, str)) or (
                isinstance(default, (list, tuple)) and all(isinstance(v, (int, float, str)) for v in default)
            ):
                lines.append(f"# {field} = {_toml_value(list(default) if isinstance(default, tuple) else default)}")
        for field in nested:
            if not demo and (name, field) in REAL_DATA_TABLES:
                continue
            # `config show` prints only the selected backend's table: name the --set that shows another's
            shown_by = f"config show --set {name}.backend={field}" if field in getattr(model, "BACKEND_SPECS", {}) else "config show"
            lines.append(f"# [stages.{name}.{field}]   (settings of {field}: see `{shown_by}`)")
        lines.append("")
    if not demo:
        for (name, field), (why, values) in REAL_DATA_TABLES.items():
            if name in registry.names:
                lines += [f"# {why}", f"[stages.{name}.{field}]", *(f"{k} = {_toml_value(v)}" for k, v in values.items()), ""]
    return "\n".join(lines)
