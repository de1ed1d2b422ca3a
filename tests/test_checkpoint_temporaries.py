"""A killed checkpoint writer's temporary is removed by the next run; a live writer's and other hosts' stay."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from pipeline.temporaries import remove_dead_writers_temporaries, temporary_beside


def test_only_dead_writers_temporaries_on_this_host_are_removed(tmp_path: Path) -> None:
    # above pid_max no process can ever hold the pid (a just-exited child's pid could be reused)
    dead_pid = int(Path("/proc/sys/kernel/pid_max").read_text()) + 1
    host = socket.gethostname()
    mine = temporary_beside(tmp_path / "latest.pt")
    names = {
        "dead": f".latest.pt.{host}.{dead_pid}.0123abcd.tmp",
        "live": mine.name,
        "other_host": f".latest.pt.some-other-host.{dead_pid}.0123abcd.tmp",
        "foreign": ".latest.pt.0123abcd.tmp",
        "short": ".x.tmp",
    }
    assert mine.name.startswith(f".latest.pt.{host}.{os.getpid()}.")
    for n in names.values():
        (tmp_path / n).write_bytes(b"partial")
    (tmp_path / "latest.pt").write_bytes(b"whole")
    assert remove_dead_writers_temporaries(tmp_path) == 1
    left = {p.name for p in tmp_path.iterdir()}
    assert left == {"latest.pt", names["live"], names["other_host"], names["foreign"], names["short"]}
