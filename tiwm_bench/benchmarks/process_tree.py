"""Run a command and sample the memory and CPU time of its process tree (Linux /proc): the command's
process and every descendant, a local Ray instance's daemons and workers included. `Measured` says how
each memory figure is counted."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field

PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")
CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def tree_pids(pid: int) -> list[int]:
    """A process and all its descendants that are alive now (Linux /proc)."""
    pids, stack = [], [pid]
    while stack:
        p = stack.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    stack.extend(int(c) for c in f.read().split())
        except (FileNotFoundError, ProcessLookupError):
            continue
        pids.append(p)
    return pids


@dataclass(frozen=True)
class ProcessSample:
    """One process at one instant: identity (pid, start time), name, state (R, S, Z...), resident
    bytes (all, and those of shared memory: /dev/shm, SysV, shared anonymous), CPU seconds so far."""

    pid: int
    start_ticks: int
    name: str
    state: str
    rss_bytes: int
    rss_shmem_bytes: int
    cpu_s: float


def sample_process(pid: int) -> ProcessSample | None:
    """Read one process from /proc/PID/stat and status (cheap); None if it is gone (or unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
        with open(f"/proc/{pid}/status") as f:
            status = f.read()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    name = stat[stat.index("(") + 1:stat.rindex(")")]
    fields = stat[stat.rindex(")") + 2:].split()  # fields[0] is field 3 (state) of proc(5)
    utime, stime, start_ticks = int(fields[11]), int(fields[12]), int(fields[19])
    kib = {key: int(value.split()[0]) for key, _, value in (line.partition(":") for line in status.splitlines())
           if key in ("VmRSS", "RssShmem")}  # absent for a zombie
    return ProcessSample(pid, start_ticks, name, fields[0], kib.get("VmRSS", 0) * 1024, kib.get("RssShmem", 0) * 1024,
                         (utime + stime) / CLOCK_TICKS_PER_S)


def pss_bytes(pid: int) -> int:
    """Proportional set size of one process (/proc/PID/smaps_rollup); 0 if gone. Costs milliseconds per
    process (the kernel walks its page tables), so it is sampled less often than RSS."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def shm_used_bytes() -> int:
    """Bytes in use on /dev/shm (0 where there is none)."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return 0
    return (st.f_blocks - st.f_bfree) * st.f_frsize


@dataclass(frozen=True)
class Measured:
    """A finished command: wall seconds, peak RSS of its process tree (bytes), output, exit status, and
    the figures below. The tree is found through /proc/PID/task/TID/children and sampled every `poll_s`
    seconds. Memory is counted three ways, each the largest value over the samples:

    - RSS: the sum of every process's resident set (/proc/PID/status VmRSS). Pages shared between
      processes (libraries, copy-on-write pages of a fork, shared memory such as Ray's object store once
      mapped) count once per process that maps them, so this overstates what the tree holds. The part
      of it that is shared memory (RssShmem: /dev/shm files such as Ray's object store, shared anonymous
      maps) is also reported on its own, summed the same way.
    - PSS: the sum of every process's proportional set size (/proc/PID/smaps_rollup): a page shared
      by k processes counts 1/k in each, so the sum counts it once — what the tree costs the machine.
      Reading it costs milliseconds per process, so it is sampled every second and at each new RSS
      peak: a peak shorter than that may be missed (RSS is the upper bound).
    - /dev/shm: how far the used bytes of /dev/shm rose above their value at the start (machine-wide:
      meaningful on a quiet machine). Shared memory that no process maps (an object store's unmapped
      pages) is in no RSS or PSS; pages that are mapped are also in PSS, so PSS + shm may count them
      twice.

    peak_pss_bytes: largest sum of PSS over the tree. peak_process_rss_bytes, peak_process_name: the
    largest RSS of one process (what one worker or the parent needs) and that process's name.
    peak_rss_shmem_bytes: largest sum of RssShmem (the shared-memory part of RSS) over the tree.
    peak_shm_bytes: largest rise of /dev/shm use.
    cpu_s: user + system CPU seconds of every process seen in the tree (each process's last sample, so up
    to `poll_s` of a process's final CPU time is missed). process_names: how many processes of each name
    were seen. lingering: processes of the tree still alive after the command exited (e.g. daemons it left
    running: their memory after the exit is not measured). sampler_cpu_s: CPU seconds the sampling itself
    took in this process (it competes with the command for the cores).
    """

    wall_s: float
    peak_rss_bytes: int
    stdout: str
    stderr: str
    returncode: int
    peak_pss_bytes: int = 0
    peak_shm_bytes: int = 0
    peak_rss_shmem_bytes: int = 0
    peak_process_rss_bytes: int = 0
    peak_process_name: str = ""
    cpu_s: float = 0.0
    process_names: dict[str, int] = field(default_factory=dict)
    lingering: list[str] = field(default_factory=list)
    sampler_cpu_s: float = 0.0


def alive_after(seen: dict[tuple[int, int], ProcessSample], grace_s: float) -> list[str]:
    """'PID name' of the processes in `seen` still running `grace_s` seconds after the command ended."""
    deadline = time.perf_counter() + grace_s
    while True:
        alive = []
        for (pid, start_ticks), s in seen.items():
            now = sample_process(pid)
            if now is not None and now.start_ticks == start_ticks and now.state != "Z":
                alive.append(f"{pid} {s.name}")
        if not alive or time.perf_counter() >= deadline:
            return alive
        time.sleep(0.1)


def run_measured(argv: list[str], poll_s: float = 0.1, env: dict[str, str] | None = None,
                 pss_poll_s: float = 1.0) -> Measured:
    """Run `argv` to completion (with `env` added to this process's environment), sampling the tree's
    RSS and CPU time every `poll_s` seconds and its PSS every `pss_poll_s` seconds and whenever the RSS
    sum reaches a new peak (then at most every 2 * `poll_s`).

    stdout and stderr go to temporary files (a pipe could fill and stall a chatty command).
    """
    shm_start = shm_used_bytes()
    seen: dict[tuple[int, int], ProcessSample] = {}
    peak_rss = peak_pss = peak_shm = peak_rss_shmem = 0
    largest: ProcessSample | None = None
    sampler_cpu_s = 0.0
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, text=True,
                                env=None if env is None else {**os.environ, **env})
        last_pss, pss_due = -pss_poll_s, False
        while proc.poll() is None:
            cpu_before, now = time.process_time(), time.perf_counter()
            samples = [s for s in map(sample_process, tree_pids(proc.pid)) if s is not None]
            for s in samples:
                seen[(s.pid, s.start_ticks)] = s
            rss = sum(s.rss_bytes for s in samples)
            pss_due = pss_due or rss > peak_rss  # a new RSS peak: read PSS now or as soon as allowed
            if now - last_pss >= pss_poll_s or (pss_due and now - last_pss >= 2 * poll_s):
                peak_pss, last_pss, pss_due = max(peak_pss, sum(pss_bytes(s.pid) for s in samples)), now, False
            peak_rss = max(peak_rss, rss)
            for s in samples:
                if largest is None or s.rss_bytes > largest.rss_bytes:
                    largest = s
            peak_rss_shmem = max(peak_rss_shmem, sum(s.rss_shmem_bytes for s in samples))
            peak_shm = max(peak_shm, shm_used_bytes() - shm_start)
            sampler_cpu_s += time.process_time() - cpu_before
            time.sleep(poll_s)
        wall_s = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    lingering = alive_after(seen, grace_s=2.0)
    names: dict[str, int] = {}
    for s in seen.values():
        names[s.name] = names.get(s.name, 0) + 1
    return Measured(wall_s, peak_rss, stdout, stderr, proc.returncode, peak_pss_bytes=peak_pss,
                    peak_shm_bytes=peak_shm, peak_rss_shmem_bytes=peak_rss_shmem,
                    peak_process_rss_bytes=largest.rss_bytes if largest else 0,
                    peak_process_name=largest.name if largest else "",
                    cpu_s=sum(s.cpu_s for s in seen.values()), process_names=dict(sorted(names.items())),
                    lingering=lingering, sampler_cpu_s=sampler_cpu_s)
