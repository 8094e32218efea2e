"""The Ray executor on a real local Ray instance (2 CPUs): the same bytes as the local pool, a failing
part named, a killed worker retried or reported, Ctrl-C stops the tasks, a stopped build resumes.

Ray workers are separate processes that import the tasks' modules: the test sources (`factories`, this
module) reach them through PYTHONPATH, set before the instance starts.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from factories import FakeSource

from tiwm_data.build import build_dataset
from tiwm_data.errors import ConfigError, WorkerDiedError
from tiwm_data.executors import get_executor
from tiwm_data.locking import LOCK_FILE
from tiwm_data.scenario import Scenario
from tiwm_data.version import package_code_sha256

ray = pytest.importorskip("ray")
from tiwm_data.ray_executor import RayExecutor, run_checked  # noqa: E402  (needs ray)

TESTS = Path(__file__).resolve().parent
pytestmark = pytest.mark.slow  # each instance takes seconds to start


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != LOCK_FILE}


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
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=128 * 1024 * 1024,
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


def test_cli_build_and_raster_through_ray_equal_the_local_pool(tmp_path: Path) -> None:
    """`--executor ray` starts its own local instance (and stops it) and writes the local pool's bytes."""
    outputs = {}
    for executor in ("local", "ray"):
        out = tmp_path / executor
        build = _run_cli("build", "--source", "synthetic", "--scenarios", "40", "--out", str(out),
                         "--executor", executor, "--workers", "2", "--no-progress")
        assert build.returncode == 0, build.stderr
        raster = _run_cli("raster", str(out), "--size", "64", "--executor", executor, "--workers", "2",
                          "--no-progress")
        assert raster.returncode == 0, raster.stderr
        outputs[executor] = _tree(out)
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
    assert _tree(tmp_path / "ray") == _tree(tmp_path / "local")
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
    assert _tree(out) == _tree(reference)
    assert ray.is_initialized()  # joined, not owned: the executor left the instance running


def test_a_killed_worker_is_retried_or_reported_naming_its_part(ray_instance: None, reference: Path,
                                                                tmp_path: Path) -> None:
    flag = tmp_path / "kill"
    flag.touch()
    retried = tmp_path / "retried"
    build_dataset(KillOnceSource(2, str(flag), once=True, num_parts=6), retried, executor=RayExecutor(2),
                  progress=False)
    assert not flag.exists() and _tree(retried) == _tree(reference)

    flag.touch()
    with pytest.raises(WorkerDiedError, match=r"a Ray worker died while running part 2 .*0 retries spent"):
        build_dataset(KillOnceSource(2, str(flag), once=False, num_parts=6), tmp_path / "reported",
                      executor=RayExecutor(2, max_retries=0), progress=False)


def test_ctrl_c_stops_the_tasks_and_the_build_resumes(reference: Path, tmp_path: Path) -> None:
    """SIGINT to a `build_dataset` on Ray (its own local instance) once parts are done: it exits, no part
    is written after it has gone, and a re-run completes the reference's bytes."""
    out = tmp_path / "ds"
    script = ("import sys; from factories import FakeSource; from tiwm_data.build import build_dataset;"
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
    assert _tree(out) == _tree(reference)
