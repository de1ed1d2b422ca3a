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
    for name in registry.names:
        model = registry.stage(name).config_model
        lines.append(f"[stages.{name}]")
        for field, info in model.model_fields.items():
            default = info.get_default(call_default_factory=True)
            if default is None:
                lines.append(f"# {field} =   (unset)")
            else:
                lines.append(f"# {field} = {_toml_value(default if not hasattr(default, 'model_dump') else default.model_dump())}")
        lines.append("")
    return "\n".join(lines)
