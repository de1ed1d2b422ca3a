"""Where the report's numbers came from: runs, their configs and inputs, software, machine, time.

A reader must be able to redo the study from this section alone: each run's
full policy/train/method config and the artifact keys it read (so
``hyperdcm-pipe cache show KEY`` finds each input), the package versions and
machine of the report, and whatever the caller adds (the demo passes its
command line and total wall time).
"""

from __future__ import annotations

import json
import os
import platform
import sys
from datetime import datetime, timezone
from typing import Any

from reporting.collect import RunRecord
from training.machine import cpu_model

PACKAGES = (
    "hyperdcm-pipe", "numpy", "pyarrow", "pydantic", "typer", "matplotlib", "torch",
    "diffusers", "torch-geometric", "geoopt", "efficientnet-pytorch", "transformers",
)  # fmt: skip


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    from pipeline.storage.entry import installed_versions

    return installed_versions(names)


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "hostname": platform.node(),
    }


def now_utc() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def run_config(run: RunRecord) -> str:
    """A run's spec as pretty JSON: configs and the artifact keys per scene."""
    s = run.spec
    return json.dumps(
        {
            "run_id": run.run_id,
            "path": str(run.path),
            "method": s.method,
            "seed": s.seed,
            "preset": s.preset,
            "scenes": list(s.scenes),
            "policy": s.policy,
            "train": s.train,
            "method_config": s.method_config,
            "inputs": s.inputs,
        },
        indent=2,
        sort_keys=False,
    )


def caller_value(v: Any) -> str:
    """How a caller's provenance value is printed: strings as they are, the rest as JSON."""
    if isinstance(v, str):
        return v
    if isinstance(v, float):
        return f"{v:.1f}"
    if isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v):
        return " ".join(v)
    return json.dumps(v, sort_keys=True, default=str)
