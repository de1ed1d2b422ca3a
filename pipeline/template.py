"""The hyperdcm.toml that `hyperdcm-pipe init` writes."""

from __future__ import annotations

import json

from pipeline.registry import StageRegistry

DEMO_SCENES = ("A", "B", "C", "D", "E")
DEMO_DATA = "data/sim"


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return json.dumps(v)  # strings and lists of scalars read back as TOML


def project_template(demo: bool, registry: StageRegistry) -> str:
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
            lines += [f"[scenes.{s}]", f'recordings = ["{DEMO_DATA}/{s}/*.mcap"]', ""]
    else:
        lines += ["[scenes.A]", 'recordings = ["data/A/*.mcap"]', "", "[scenes.B]", 'recordings = ["data/B/*.mcap"]', ""]
    lines.append("# Stage settings, shown at their defaults; `hyperdcm-pipe config show` lists every one.")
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
            lines.append(f"# [stages.{name}.{field}]   (settings of {field}: see `config show`)")
        lines.append("")
    return "\n".join(lines)
