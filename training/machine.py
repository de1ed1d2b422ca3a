"""What kind of machine trained a run: the CPU, the instruction set torch's kernels use, the torch build.

One seed gives the same bits only on one kind of CPU with one torch build:
torch picks its float kernels by the instruction set (AVX2, AVX-512), so a
run trained elsewhere differs in the weights' last digits, a test case near
the success radius can flip, and a cluster memory's decisions follow the
embeddings' last digits. Each run keeps, per stage, the kinds of machine
that trained and evaluated it (``machine.json`` in its folder); the report
says when the runs it compares come from more than one kind.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path
from typing import Any

#: the file in a run directory
MACHINE_FILE = "machine.json"


#: where Linux describes the CPU
CPU_INFO = Path("/proc/cpuinfo")


def cpu_model() -> str:
    """The CPU's model name: /proc/cpuinfo on Linux (on ARM, which has no model name there, the implementer and
    part numbers), ``machdep.cpu.brand_string`` on macOS, else what the platform module says.

    platform.processor() says only "aarch64" or "arm", which would make every ARM CPU one kind of machine."""
    try:
        arm: dict[str, str] = {}
        for line in CPU_INFO.read_text(errors="replace").splitlines():
            key, sep, value = line.partition(":")
            key = key.strip()
            if sep and key in ("model name", "Model", "cpu model"):
                return " ".join(value.split())
            if sep and key in ("CPU implementer", "CPU part") and key not in arm:
                arm[key] = value.strip()
        if len(arm) == 2:
            return f"ARM CPU implementer {arm['CPU implementer']}, part {arm['CPU part']}"
    except OSError:
        pass
    if platform.system() == "Darwin":
        import subprocess

        try:
            brand = subprocess.run(["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True, timeout=5).stdout
        except (OSError, subprocess.SubprocessError):
            brand = ""
        if brand.strip():
            return " ".join(brand.split())
    return platform.processor() or platform.machine() or "unknown"


def describe_machine(device: str = "cpu") -> dict[str, str]:
    """This machine as a run records it: what decides the bits a seed gives."""
    import torch

    out = {
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "torch_cpu_capability": str(torch.backends.cpu.get_cpu_capability()),
        "device": str(device),
    }
    if str(device).startswith("cuda") and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return out


def machine_kind(desc: dict[str, Any]) -> str:
    """One line naming a kind of machine: runs of one kind give one seed the same bits."""
    where = desc.get("gpu") or f"{desc.get('cpu', '?')}, {desc.get('torch_cpu_capability', '?')}"
    return f"{where}, torch {desc.get('torch', '?')}"


def record_machine(run_path: Path, stage: int, desc: dict[str, str]) -> None:
    """Add ``desc`` to the kinds of machine that worked on ``stage`` (1-based) of the run in ``run_path``."""
    from pipeline.temporaries import write_atomic

    stages = read_machines(run_path)
    kinds = stages.setdefault(stage, [])
    if desc in kinds:
        return
    kinds.append(desc)
    body = json.dumps({"stages": {str(s): k for s, k in sorted(stages.items())}}, indent=2, sort_keys=True) + "\n"
    write_atomic(run_path / MACHINE_FILE, lambda f: f.write(body.encode()))


def read_machines(run_path: Path) -> dict[int, list[dict[str, str]]]:
    """{stage: [machine descriptions]} of a run; empty when it has no record (trained before runs kept one)
    or the record cannot be read (it then vouches for nothing)."""
    try:
        raw = json.loads((run_path / MACHINE_FILE).read_text())
        stages = raw["stages"]
        out = {int(s): [dict(d) for d in kinds if isinstance(d, dict)] for s, kinds in stages.items() if isinstance(kinds, list)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return {}
    return {s: [{str(k): str(v) for k, v in d.items()} for d in kinds] for s, kinds in out.items()}
