"""The Ray executor on a real local Ray instance (2 CPUs): the same bytes as the local pool, a failing
part named, a killed worker retried or reported, Ctrl-C stops the tasks, a stopped build resumes; and on
a two-node cluster on this machine (Ray's `cluster_utils.Cluster`: a head and a second raylet): parts run
on both nodes with the same bytes, and a node lost mid-build has its part re-run on the other node or,
without retries, reported naming the part.

Ray workers are separate processes that import the tasks' modules: the test sources (`factories`, this
module) reach them through PYTHONPATH, set before the instance starts.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from factories import FakeSource, written_files

from tiwm_data.build.builder import build_dataset
from tiwm_data.core.errors import ConfigError, WorkerDiedError
from tiwm_data.core.version import package_code_sha256
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.executors.factory import get_executor

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from tiwm_data.executors.ray import RayExecutor, run_checked  # noqa: E402  (needs ray)

TESTS = Path(__file__).resolve().parent
pytestmark = pytest.mark.slow  # each instance takes seconds to start


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}


class KillOnceSource(FakeSource):
    """Kills its worker process in `kill_part` while `kill_flag` exists; with `once`, removes the flag
    first, so a retry of the part succeeds."""

    def __init__(self, kill_part: int, kill_flag: str, once: bool, **kwargs) -> None:
        super().__init__(**kwargs)
        self.kill_part, self.kill_flag, self.once = kill_part, kill_flag, once

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        if part_index == self.kill_part and os.path.exists(self.kill_flag):
            if self.once:
                os.unlink(self.kill_flag)
            os.kill(os.getpid(), signal.SIGKILL)
        yield from super().part_scenarios(part_index)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "ds"
    build_dataset(FakeSource(num_parts=6), out, executor="sequential", progress=False)
    return out


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[None]:
    """One local instance for the in-process tests; RayExecutor joins it (and leaves it running)."""
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = _env()["PYTHONPATH"]  # the raylet starts workers with this environment
    # address="local": a new instance, never the cluster that RAY_ADDRESS or /tmp/ray/ray_current_cluster
    # names (`two_nodes` below writes that file, and so may a test run beside this one).
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=128 * 1024 * 1024,
             logging_level=logging.WARNING)
    try:
        yield
    finally:
        ray.shutdown()
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


def _run_cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tiwm_data.cli", *argv], capture_output=True, text=True,
                          env=_env(), timeout=600)


@pytest.fixture(scope="module")
def synthetic_local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`tiwm-data build` of 40 synthetic scenarios (2 parts) by the local pool: the bytes every Ray build of
    them must write. Read only: a test that rasters it copies it."""
    out = tmp_path_factory.mktemp("synthetic-local") / "ds"
    build = _run_cli("build", "--source", "synthetic", "--scenarios", "40", "--out", str(out), "--executor", "local",
                     "--workers", "2", "--no-progress")
    assert build.returncode == 0, build.stderr
    return out


def test_cli_build_and_raster_through_ray_equal_the_local_pool(synthetic_local: Path, tmp_path: Path) -> None:
    """`--executor ray` starts its own local instance (and stops it) and writes the local pool's bytes."""
    outputs = {}
    for executor in ("local", "ray"):
        out = tmp_path / executor
        if executor == "local":
            shutil.copytree(synthetic_local, out)
        else:
            build = _run_cli("build", "--source", "synthetic", "--scenarios", "40", "--out", str(out),
                             "--executor", executor, "--workers", "2", "--no-progress")
            assert build.returncode == 0, build.stderr
        raster = _run_cli("raster", str(out), "--size", "64", "--executor", executor, "--workers", "2",
                          "--no-progress")
        assert raster.returncode == 0, raster.stderr
        outputs[executor] = written_files(out)
    assert len(outputs["ray"]) > 10 and outputs["ray"] == outputs["local"]


def test_cli_joins_a_running_cluster(ray_instance: None, tmp_path: Path) -> None:
    """`--ray-address` joins a running cluster (here this process's instance, by its GCS address), writes
    the local pool's bytes and leaves the cluster running."""
    address = ray.get_runtime_context().gcs_address
    for executor in ("local", "ray"):
        extra = ("--ray-address", address) if executor == "ray" else ()
        build = _run_cli("build", "--source", "synthetic", "--scenarios", "20", "--out", str(tmp_path / executor),
                         "--executor", executor, "--workers", "2", "--no-progress", *extra)
        assert build.returncode == 0, build.stderr
    assert written_files(tmp_path / "ray") == written_files(tmp_path / "local")
    assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2  # still up


def test_a_task_runs_only_where_the_code_is_the_drivers() -> None:
    assert run_checked(package_code_sha256(), abs, -3) == 3
    with pytest.raises(ConfigError, match=r"runs other tiwm code .* install the same tiwm on every node"):
        run_checked("0" * 64, abs, -3)


def test_options_are_checked_before_ray_starts() -> None:
    with pytest.raises(ConfigError, match="only for executor ray"):
        get_executor("local", 2, "10.0.0.1:6379")
    with pytest.raises(ConfigError, match="workers: must be in"):
        RayExecutor(workers=0)
    with pytest.raises(ConfigError, match="max_retries: must be an integer >= 0"):
        RayExecutor(max_retries=-1)


def _size_and_total(shared: dict[str, int], own: list[int]) -> tuple[int, int]:
    return len(shared), sum(own)


def test_only_the_shared_arguments_go_to_the_object_store(ray_instance: None,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The object every task passes is put once; each task's own list goes with its task (Ray frees it
    when the task ends), so the driver does not keep every task's arguments until the last one."""
    puts: list[Any] = []
    real_put = ray.put
    monkeypatch.setattr(ray, "put", lambda value, **kwargs: puts.append(value) or real_put(value, **kwargs))
    shared = {f"log-{i}": i for i in range(100)}
    tasks = [(shared, [i, i]) for i in range(6)]
    results = sorted(RayExecutor(2).map_unordered(_size_and_total, tasks))
    assert results == [(100, 2 * i) for i in range(6)]
    assert len(puts) == 1 and puts[0] is shared


def test_a_failing_part_is_named_and_the_build_resumes(ray_instance: None, reference: Path, tmp_path: Path) -> None:
    flag = tmp_path / "fail"
    flag.touch()
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError, match=r"injected failure in part 3"):
        build_dataset(FakeSource(num_parts=6, fail_part=3, fail_flag=str(flag)), out, executor=RayExecutor(2),
                      progress=False)
    assert not (out / "manifest.json").exists() and not list(out.glob("*/part-00003.parquet"))
    flag.unlink()
    result = build_dataset(FakeSource(num_parts=6), out, executor=RayExecutor(2), progress=False)
    assert result.parts_reused >= 1 and result.parts_built + result.parts_reused == 6
    assert written_files(out) == written_files(reference)
    assert ray.is_initialized()  # joined, not owned: the executor left the instance running


def test_a_killed_worker_is_retried_or_reported_naming_its_part(ray_instance: None, reference: Path,
                                                                tmp_path: Path) -> None:
    flag = tmp_path / "kill"
    flag.touch()
    retried = tmp_path / "retried"
    build_dataset(KillOnceSource(2, str(flag), once=True, num_parts=6), retried, executor=RayExecutor(2),
                  progress=False)
    assert not flag.exists() and written_files(retried) == written_files(reference)

    flag.touch()
    with pytest.raises(WorkerDiedError, match=r"a Ray worker died while running part 2 .*0 retries spent"):
        build_dataset(KillOnceSource(2, str(flag), once=False, num_parts=6), tmp_path / "reported",
                      executor=RayExecutor(2, max_retries=0), progress=False)


def test_ctrl_c_stops_the_tasks_and_the_build_resumes(reference: Path, tmp_path: Path) -> None:
    """SIGINT to a `build_dataset` on Ray (its own local instance) once parts are done: it exits, no part
    is written after it has gone, and a re-run completes the reference's bytes."""
    out = tmp_path / "ds"
    script = ("import sys; from factories import FakeSource; from tiwm_data.build.builder import build_dataset;"
              "build_dataset(FakeSource(num_parts=6, delay_s=1.0), sys.argv[1], executor='ray', workers=2, "
              "progress=False)")
    process = subprocess.Popen([sys.executable, "-c", script, str(out)], env=_env(), stderr=subprocess.PIPE,
                               text=True)
    markers = out / "_build" / "parts"
    try:
        deadline = time.monotonic() + 120
        while len(list(markers.glob("*.json"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(list(markers.glob("*.json"))) >= 2, "the build did not get going"
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode != 0 and "KeyboardInterrupt" in stderr
    done = sorted(p.name for p in markers.glob("*.json"))
    time.sleep(2.5)  # longer than a part takes: a task still running would finish one now
    assert sorted(p.name for p in markers.glob("*.json")) == done and len(done) < 6
    assert not (out / "manifest.json").exists()

    result = build_dataset(FakeSource(num_parts=6), out, executor="local", workers=2, progress=False)
    assert result.parts_reused == len(done)
    assert written_files(out) == written_files(reference)


# --- Two nodes: Ray's test cluster, a head and a second raylet on this machine ------------------------

class NodeMarkingSource(FakeSource):
    """Leaves `<marks>/part-<i>-on-<node id>` on the shared filesystem as each part starts, so a test
    sees which Ray node ran a part (and ran it again, after its first node was lost)."""

    def __init__(self, marks: str, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.marks = marks

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        node = ray.get_runtime_context().get_node_id()
        Path(self.marks, f"part-{part_index}-on-{node}").touch()
        yield from super().part_scenarios(part_index)


def _build_on_cluster(address: str, out: str, marks: str, delay_s: str, max_retries: str) -> None:
    """What a driver process runs (`_start_driver`): `build_dataset` of the reference's 6 parts with a
    RayExecutor that joins the cluster at `address` (2 parts in flight)."""
    build_dataset(NodeMarkingSource(marks, num_parts=6, delay_s=float(delay_s)), out,
                  executor=RayExecutor(2, address=address, max_retries=int(max_retries)), progress=False)


def _start_driver(cluster: Cluster, out: Path, marks: Path, delay_s: float, max_retries: int) -> subprocess.Popen[str]:
    marks.mkdir()
    return subprocess.Popen(
        [sys.executable, "-c", "import sys, test_ray; test_ray._build_on_cluster(*sys.argv[1:])", cluster.address,
         str(out), str(marks), str(delay_s), str(max_retries)],
        env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _nodes_by_part(marks: Path) -> dict[int, list[str]]:
    """Part index -> the ids of the nodes that started it."""
    runs: dict[int, list[str]] = {}
    for mark in sorted(marks.iterdir()):
        _, part, _, node = mark.name.split("-", 3)
        runs.setdefault(int(part), []).append(node)
    return runs


@pytest.fixture(scope="module")
def two_nodes() -> Iterator[Cluster]:
    """A head and a worker node of 1 CPU each, as `ray start --head` and `ray start --address` make them on
    two machines (they share this one's filesystem, as the cluster's nodes share one).

    This process only runs the cluster: every build is driven by a process of its own that joins it by
    its address, as `tiwm-data build --ray-address ADDR` does (RayExecutor(address=...) connects, and
    disconnects at the end). A driver is one per process, and this one may still be connected to
    `ray_instance`, which RayExecutor would then reuse instead of joining the cluster. Drivers attach to
    the head's raylet (Ray prefers the head among the nodes of one host), so removing the worker node
    never takes a driver with it. Token authentication, Ray's default, as for `ray_instance` (the
    cluster sets RAY_AUTH_MODE=token in this environment, which the drivers inherit, and uses the token in
    ~/.ray, made if missing): a cluster without it would switch this process's mode and cut off its
    connection to `ray_instance` ("InvalidAuthToken" in Ray's log thread). The GCS checks
    every node's health each 0.5 s and declares it dead after 3 failures (Ray's default: 5 of 3 s), so a
    node that vanishes without a word is known to be lost in about 2 s, not 15 s."""
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = _env()["PYTHONPATH"]  # each raylet starts its workers with this environment
    cluster = None
    try:
        health = {"health_check_period_ms": 500, "health_check_failure_threshold": 3}
        cluster = Cluster(initialize_head=True,
                          head_node_args={"num_cpus": 1, "include_dashboard": False, "_system_config": health})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        yield cluster
    finally:
        if cluster is not None:
            cluster.shutdown()
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved


@pytest.fixture
def worker_node(two_nodes: Cluster) -> Any:
    """The cluster's non-head node; a new one where an earlier test removed it."""
    if not two_nodes.worker_nodes:
        two_nodes.add_node(num_cpus=1)
        two_nodes.wait_for_nodes()
    return next(iter(two_nodes.worker_nodes))


def test_cli_build_on_a_two_node_cluster_equals_the_local_pool(two_nodes: Cluster, worker_node: Any,
                                                               synthetic_local: Path, tmp_path: Path) -> None:
    """`--ray-address` of a two-node cluster: 40 scenarios are 2 parts, both in flight at once (no
    --workers: the cluster's 2 CPUs), so one runs on each node's single CPU (the next test sees that
    happen); the bytes are the local pool's."""
    out = tmp_path / "ds"
    build = _run_cli("build", "--source", "synthetic", "--scenarios", "40", "--out", str(out), "--executor", "ray",
                     "--ray-address", two_nodes.address, "--no-progress")
    assert build.returncode == 0, build.stderr
    assert len(written_files(out)) > 3 and written_files(out) == written_files(synthetic_local)


def test_a_build_on_two_nodes_runs_parts_on_both_and_writes_the_reference_bytes(
        two_nodes: Cluster, worker_node: Any, reference: Path, tmp_path: Path) -> None:
    """A driver joining by address: with 2 parts in flight and 1 CPU a node, the head and the worker node
    each run parts, every part runs once, and the bytes are the sequential reference's."""
    driver = _start_driver(two_nodes, tmp_path / "ds", tmp_path / "marks", delay_s=0.3, max_retries=2)
    _, stderr = driver.communicate(timeout=120)
    assert driver.returncode == 0, stderr
    runs = _nodes_by_part(tmp_path / "marks")
    assert sorted(runs) == list(range(6)) and all(len(nodes) == 1 for nodes in runs.values())  # each ran once
    assert {nodes[0] for nodes in runs.values()} == {two_nodes.head_node.node_id, worker_node.node_id}
    assert written_files(tmp_path / "ds") == written_files(reference)


def _lose_the_worker_mid_part(cluster: Cluster, worker: Any, out: Path, marks: Path,
                              max_retries: int) -> tuple[subprocess.Popen[str], str, int]:
    """Start a build of 1 s parts, kill the worker node (SIGKILL to its raylet and workers, no goodbye to
    the cluster) once a part has started on it, and let the build end: (driver, its stderr, that part)."""
    driver = _start_driver(cluster, out, marks, delay_s=1.0, max_retries=max_retries)
    try:
        deadline = time.monotonic() + 60
        lost = []
        while not lost and driver.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
            lost = [part for part, nodes in _nodes_by_part(marks).items() if worker.node_id in nodes]
        assert lost, "no part started on the worker node"
        cluster.remove_node(worker, allow_graceful=False)
        _, stderr = driver.communicate(timeout=120)
    finally:
        driver.kill()
    return driver, stderr, lost[0]


def test_a_lost_nodes_part_is_retried_on_the_other_node(two_nodes: Cluster, worker_node: Any, reference: Path,
                                                        tmp_path: Path) -> None:
    """Ray re-runs the lost node's part on the head (max_retries=1): the build completes and its bytes
    are the reference's, whatever the lost run had begun to write."""
    driver, stderr, lost = _lose_the_worker_mid_part(two_nodes, worker_node, tmp_path / "ds", tmp_path / "marks",
                                                     max_retries=1)
    assert driver.returncode == 0, stderr
    runs = _nodes_by_part(tmp_path / "marks")
    assert runs[lost] == sorted([worker_node.node_id, two_nodes.head_node.node_id])  # on the worker, then the head
    assert sorted(runs) == list(range(6))
    assert written_files(tmp_path / "ds") == written_files(reference)


def test_a_lost_node_without_retries_is_reported_naming_its_part(two_nodes: Cluster, worker_node: Any,
                                                                 tmp_path: Path) -> None:
    """max_retries=0: the part the lost node ran is reported as one WorkerDiedError naming it (Ray raises
    NodeDiedError, which the executor catches), the build stops and writes no manifest."""
    out = tmp_path / "ds"
    driver, stderr, lost = _lose_the_worker_mid_part(two_nodes, worker_node, out, tmp_path / "marks", max_retries=0)
    assert driver.returncode != 0
    died = [line for line in stderr.splitlines() if line.startswith("tiwm_data.core.errors.WorkerDiedError: ")]
    assert len(died) == 1, stderr
    assert f"a Ray worker died while running part {lost} (" in died[0] and "0 retries spent" in died[0]
    assert not (out / "manifest.json").exists()
