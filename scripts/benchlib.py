"""What the benchmark scripts share: run a command and sample the peak memory of its process tree."""

from __future__ import annotations

import os
import subprocess
import time
from dataclasses import dataclass


def tree_rss_bytes(pid: int) -> int:
    """Total resident memory of a process and all its descendants (Linux /proc); 0 where unreadable."""
    total, stack = 0, [pid]
    while stack:
        p = stack.pop()
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    stack.extend(int(c) for c in f.read().split())
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


@dataclass(frozen=True)
class Measured:
    """A finished command: wall seconds, peak RSS of its process tree (bytes), output, exit status."""

    wall_s: float
    peak_rss_bytes: int
    stdout: str
    stderr: str
    returncode: int


def run_measured(argv: list[str], poll_s: float = 0.1) -> Measured:
    """Run `argv` to completion, sampling the tree's RSS every `poll_s` seconds."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, tree_rss_bytes(proc.pid))
        time.sleep(poll_s)
    wall_s = time.perf_counter() - start
    stdout, stderr = proc.communicate()
    return Measured(wall_s, peak, stdout, stderr, proc.returncode)
