"""Measuring a command's process tree (tiwm_bench.benchmarks.process_tree): memory held by a child of the
command counts, output and exit status come back, and nothing is left running unnoticed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

from tiwm_bench.benchmarks.process_tree import run_measured, sample_process, tree_pids

MIB = 2**20
#: A parent that starts a child holding 200 MiB of written (so resident) memory for a second.
PARENT_AND_CHILD = textwrap.dedent("""
    import subprocess, sys
    child = "import time; block = bytearray(200 * 2**20); block[::4096] = b'x' * len(block[::4096]); time.sleep(1)"
    subprocess.run([sys.executable, "-c", child], check=True)
    print("out", flush=True)
    print("err", file=sys.stderr)
    sys.exit(3)
""")


def test_the_memory_of_a_child_counts_and_output_and_status_come_back() -> None:
    run = run_measured([sys.executable, "-c", PARENT_AND_CHILD], poll_s=0.05)
    assert (run.returncode, run.stdout, run.stderr) == (3, "out\n", "err\n")
    assert run.peak_rss_bytes >= 200 * MIB and run.peak_process_rss_bytes >= 200 * MIB
    assert run.peak_rss_bytes > run.peak_process_rss_bytes  # the parent's memory is in the sum too
    assert 150 * MIB <= run.peak_pss_bytes <= run.peak_rss_bytes  # the child's pages are its own
    assert sum(run.process_names.values()) == 2, run.process_names  # the command and its child
    assert run.peak_process_name == os.path.basename(sys.executable)[:15]  # /proc/PID/stat's name: 15 characters
    assert run.cpu_s > 0 and run.wall_s >= 1.0 and run.lingering == []


def test_a_process_and_its_tree_are_read_from_proc() -> None:
    me = sample_process(os.getpid())
    assert me is not None and me.pid == os.getpid() and me.state in "RS" and me.rss_bytes > 0 and me.cpu_s > 0
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        pids = tree_pids(os.getpid())
        assert pids[0] == os.getpid() and child.pid in pids
    finally:
        child.kill()
        child.wait()
    assert sample_process(2**22 + 1) is None  # above the largest pid Linux hands out: no such process
