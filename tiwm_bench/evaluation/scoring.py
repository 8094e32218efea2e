"""Score any planner on a dataset split: every metric of the report from one pass over the scenarios
(`evaluate_planner` -> `SampleScores`), and the per-sample file beside eval.json that the report's
paired tests read back (`write_samples`, `read_samples`)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tiwm_bench.metrics.collision import AgentBoxes, collision_rates, ego_box_collisions, planned_headings_rad
from tiwm_bench.metrics.open_loop import (
    PROTOCOL_HORIZONS_S,
    MetricInputError,
    l2_at_horizons_m,
    mean_std,
    per_mode_l2_m,
    per_step_l2_m,
    summarize_l2,
)
from tiwm_bench.planners.baselines import Baseline
from tiwm_data.core.errors import OutputDirError
from tiwm_data.core.geometry import to_ego_frame
from tiwm_data.dataset.reader import Dataset
from tiwm_data.dataset.samples import (
    SampleSpec,
    future_frame_indices,
    future_poses_in_ego_frame_batch,
    sample_anchor_frames,
)
from tiwm_data.dataset.scenario import EgoTrack, Scenario
from tiwm_data.storage.writer import PARQUET_COMPRESSION, atomic_write_bytes

if TYPE_CHECKING:
    from tiwm_data.raster.loader import SampleSplit

#: A sample whose ego speed at the anchor is below this (m/s) counts as stopped, at or above as moving.
#: 0.5 m/s is 0.25 m of rear-axle travel in the last 0.5 s: standing, creeping off or sensor jitter,
#: where constant velocity is trivially right and a planner mainly has to guess when the ego starts.
STOPPED_SPEED_MPS: Final[float] = 0.5
SAMPLES_FORMAT: Final[str] = "tiwm-eval-samples-1"

#: A planner: (scenario, anchors (S,), spec) -> (modes_xy_m, mode_weights), where modes_xy_m is float64
#: (S, K, T, 2), K candidate plans of rear-axle x_m, y_m at t+0.5 … t+3.0 s in the ego frame at each
#: anchor t (K = 1 for single plans), and mode_weights float64 (S, K) the planner's confidence: the
#: MAX/AVG tables score the highest-weight mode, minADE_K / minFDE_K all K.
Planner = Callable[[Scenario, np.ndarray, SampleSpec], tuple[np.ndarray, np.ndarray]]


def split_scenarios(dataset: Dataset, split: SampleSplit) -> Iterator[Scenario]:
    """The dataset's scenarios of `split` ("train", "val" or "all"), part by part, in table order."""
    for scenario in dataset.iter_scenarios():
        if split == "all" or scenario.meta.split == split:
            yield scenario


def future_agent_boxes(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> AgentBoxes:
    """The agent boxes logged at t+step_s … t+T·step_s for each anchor t, in the ego frame at t:
    float64 (S, T, A) arrays, A the most agents of one step. Agents of every category count (a plan
    through a parked car or a pedestrian collides)."""
    agents, ego = scenario.agents, scenario.ego
    frames = future_frame_indices(anchors, spec)  # (S, T)
    # Agent rows are sorted by frame: rows of frame f are [first[f], first[f + 1]).
    first = np.searchsorted(agents.frame_index, np.arange(len(ego) + 1), side="left")
    start, count = first[frames], first[frames + 1] - first[frames]
    width = int(count.max()) if count.size else 0
    slot = np.arange(width)
    valid = slot < count[..., None]  # (S, T, A)
    rows = np.where(valid, start[..., None] + slot, 0)
    x_m, y_m, heading_rad = to_ego_frame(
        agents.x_world_m[rows], agents.y_world_m[rows], agents.heading_world_rad[rows],
        ego.x_world_m[anchors][:, None, None], ego.y_world_m[anchors][:, None, None],
        ego.heading_world_rad[anchors][:, None, None])
    return AgentBoxes(
        x_m=x_m,
        y_m=y_m,
        heading_rad=heading_rad,
        length_m=agents.length_m[rows],
        width_m=agents.width_m[rows],
        valid=valid,
    )


@dataclass(frozen=True)
class SampleScores:
    """Per-sample results of one planner on one split.

    Attributes:
        scenario_ids: (S,) the sample's scenario, in evaluation order.
        anchor_frames: int64 (S,) the sample's anchor frame.
        top1_l2_m: float64 (S, T) error of the highest-weight mode at every waypoint.
        min_ade_m: float64 (S,) best-of-K all-step ADE.
        min_fde_m: float64 (S,) best-of-K error at the last waypoint.
        collides: bool (S, T) the highest-weight plan's ego box overlaps a logged agent box.
        gt_collides: bool (S, T) the logged ego box does (those steps are not counted).
        num_modes: K.
        step_s: time between waypoints.
        top1_mode: int64 (S,) index of the highest-weight mode (the one scored by top1_l2_m).
        best_mode: int64 (S,) index of the mode with the smallest all-step ADE (the one behind
            min_ade_m). Ties go to the lowest index in both.
        speed_mps: float64 (S,) ego speed at the anchor t (`anchor_speed_mps`).
    """

    scenario_ids: list[str]
    anchor_frames: np.ndarray
    top1_l2_m: np.ndarray
    min_ade_m: np.ndarray
    min_fde_m: np.ndarray
    collides: np.ndarray
    gt_collides: np.ndarray
    num_modes: int
    step_s: float
    top1_mode: np.ndarray
    best_mode: np.ndarray
    speed_mps: np.ndarray

    @property
    def ade_m(self) -> np.ndarray:
        """float64 (S,) MAX-protocol ADE of the top-1 mode: the mean of its errors at 1, 2 and 3 s."""
        ade_m: np.ndarray = l2_at_horizons_m(self.top1_l2_m, PROTOCOL_HORIZONS_S, self.step_s).mean(axis=1)
        return ade_m

    @property
    def fde_m(self) -> np.ndarray:
        """float64 (S,) MAX-protocol FDE of the top-1 mode: its error at 3 s."""
        return l2_at_horizons_m(self.top1_l2_m, PROTOCOL_HORIZONS_S, self.step_s)[:, -1]

    @property
    def stopped(self) -> np.ndarray:
        """bool (S,) speed_mps < STOPPED_SPEED_MPS."""
        return self.speed_mps < STOPPED_SPEED_MPS

    def mode_accuracy(self) -> float | None:
        """Fraction of samples whose highest-weight mode is also the best-of-K mode; None for K = 1."""
        return None if self.num_modes == 1 else float(np.mean(self.top1_mode == self.best_mode))

    def speed_split(self) -> dict[str, Any]:
        """MAX-protocol ADE / FDE of the stopped and the moving samples (`STOPPED_SPEED_MPS`), with counts.

        {"stopped_below_mps", "stopped": {"num_samples", "ade_m", "fde_m"}, "moving": {...}}; ade_m and
        fde_m are {"mean", "std"} (population std) or None for a group without samples.
        """
        ade, fde, stopped = self.ade_m, self.fde_m, self.stopped
        out: dict[str, Any] = {"stopped_below_mps": STOPPED_SPEED_MPS}
        for name, mask in (("stopped", stopped), ("moving", ~stopped)):
            count = int(mask.sum())
            group: dict[str, Any] = {"num_samples": count}
            for key, values in (("ade_m", ade), ("fde_m", fde)):
                cell = mean_std(values[mask], key) if count else None
                group[key] = None if cell is None else {"mean": cell.mean, "std": cell.std}
            out[name] = group
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-ready: every protocol (see `PlanningMetrics`), best-of-K, mode accuracy, the stopped /
        moving split and collision rates."""
        out = summarize_l2(self.top1_l2_m, self.step_s).to_dict()
        min_ade, min_fde = mean_std(self.min_ade_m, "min_ade_m"), mean_std(self.min_fde_m, "min_fde_m")
        out.update({
            "num_modes": self.num_modes,
            "min_ade_m": {"mean": min_ade.mean, "std": min_ade.std},
            "min_fde_m": {"mean": min_fde.mean, "std": min_fde.std},
            "mode_accuracy": self.mode_accuracy(),
            "speed_split": self.speed_split(),
            "collision": collision_rates(self.collides, self.gt_collides, step_s=self.step_s).to_dict(),
        })
        return out


def anchor_speed_mps(ego: EgoTrack, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> np.ndarray:
    """Ego speed at each anchor t from the logged rear-axle displacement over the last step_s.

    speed = ||p_t - p_{t-step}|| / step_s with p the world rear-axle position at frames t - step_frames
    and t: the same two poses the constant-velocity baseline reads. An anchor closer than step_frames
    to the first frame (only with history_frames = 1) uses the frames it has; anchor 0 falls back to
    the logged body velocity at t. float64 (num_anchors,), m/s.
    """
    anchors = np.asarray(anchors, dtype=np.int64).reshape(-1)
    previous = np.maximum(anchors - spec.step_frames, 0)
    elapsed_s = (anchors - previous) * (spec.frame_interval_us / 1e6)
    travelled_m = np.hypot(ego.x_world_m[anchors] - ego.x_world_m[previous],
                           ego.y_world_m[anchors] - ego.y_world_m[previous])
    logged_mps = np.hypot(ego.vx_body_mps[anchors], ego.vy_body_mps[anchors])
    speed_mps: np.ndarray = np.where(elapsed_s > 0, travelled_m / np.where(elapsed_s > 0, elapsed_s, 1.0), logged_mps)
    return speed_mps


def _checked_plans(modes_xy_m: np.ndarray, weights: np.ndarray, num_samples: int, spec: SampleSpec,
                   scenario_id: str) -> tuple[np.ndarray, np.ndarray]:
    modes = np.asarray(modes_xy_m, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if modes.ndim != 4 or modes.shape[0] != num_samples or modes.shape[2:] != (spec.future_steps, 2):
        raise MetricInputError(f"scenario {scenario_id}: planner returned modes of shape {modes.shape}, "
                               f"expected ({num_samples}, K, {spec.future_steps}, 2)")
    if weights.shape != modes.shape[:2]:
        raise MetricInputError(f"scenario {scenario_id}: planner returned mode weights of shape {weights.shape}, "
                               f"expected {modes.shape[:2]}")
    return modes, weights


def evaluate_planner(scenarios: Iterator[Scenario] | list[Scenario], planner: Planner,
                     spec: SampleSpec = SampleSpec()) -> SampleScores:
    """Plan every sample of `scenarios` and score it against the logged future.

    The split is walked scenario by scenario (one scenario's agents in memory at a time): the
    logged future poses and agent boxes at the same instants are computed, and only per-sample
    errors, mode choices, the ego speed and collision flags are kept.

    Raises:
        MetricInputError: no sample at all, a planner output of the wrong shape, or non-finite plans.
    """
    ids: list[str] = []
    anchors_all, l2_all, min_ade, min_fde, collides, gt_collides = [], [], [], [], [], []
    top1_modes, best_modes, speeds = [], [], []
    num_modes, num_scenarios = None, 0
    for scenario in scenarios:
        num_scenarios += 1
        # A scenario logged at another rate is cut with the same step and stride in seconds.
        own = spec if scenario.meta.frame_interval_us == spec.frame_interval_us else replace(
            spec, frame_interval_us=scenario.meta.frame_interval_us)
        anchors = sample_anchor_frames(len(scenario.ego), own)
        if anchors.size == 0:
            continue
        sid = scenario.meta.scenario_id
        modes, weights = _checked_plans(*planner(scenario, anchors, own), anchors.size, own, sid)
        if num_modes is None:
            num_modes = modes.shape[1]
        gt = future_poses_in_ego_frame_batch(scenario.ego, anchors, own)  # (S, T, 3)
        top1_mode = weights.argmax(axis=1)
        top1 = modes[np.arange(anchors.size), top1_mode]
        per_mode = per_mode_l2_m(modes, gt[..., :2])  # (S, K, T)
        per_mode_ade = per_mode.mean(axis=2)  # (S, K)
        boxes = future_agent_boxes(scenario, anchors, own)
        ids.extend([sid] * anchors.size)
        anchors_all.append(anchors)
        l2_all.append(per_step_l2_m(top1, gt[..., :2]))
        min_ade.append(per_mode_ade.min(axis=1))
        min_fde.append(per_mode[:, :, -1].min(axis=1))
        top1_modes.append(top1_mode.astype(np.int64))
        best_modes.append(per_mode_ade.argmin(axis=1).astype(np.int64))
        speeds.append(anchor_speed_mps(scenario.ego, anchors, own))
        collides.append(ego_box_collisions(top1, planned_headings_rad(top1), boxes))
        gt_collides.append(ego_box_collisions(gt[..., :2], gt[..., 2], boxes))
    if not ids or num_modes is None:
        needed = spec.history_span_frames + spec.future_span_frames + 1
        raise MetricInputError(f"scenarios: no samples to score in {num_scenarios} scenarios "
                               f"(a sample needs {needed} frames)")
    return SampleScores(
        scenario_ids=ids, anchor_frames=np.concatenate(anchors_all), top1_l2_m=np.concatenate(l2_all),
        min_ade_m=np.concatenate(min_ade), min_fde_m=np.concatenate(min_fde),
        collides=np.concatenate(collides), gt_collides=np.concatenate(gt_collides),
        num_modes=int(num_modes), step_s=float(spec.step_s), top1_mode=np.concatenate(top1_modes),
        best_mode=np.concatenate(best_modes), speed_mps=np.concatenate(speeds),
    )


# --- the per-sample file --------------------------------------------------------------------

_META_FORMAT: Final[bytes] = b"tiwm.format"
_META_STEP_S: Final[bytes] = b"tiwm.step_s"
_META_NUM_MODES: Final[bytes] = b"tiwm.num_modes"
_META_STOPPED: Final[bytes] = b"tiwm.stopped_below_mps"


def samples_path(eval_path: str | Path) -> Path:
    """The per-sample file beside an eval document: eval.json -> eval-samples.parquet,
    eval-epoch-003.json -> eval-epoch-003-samples.parquet."""
    path = Path(eval_path)
    return path.with_name(f"{path.stem}-samples.parquet")


def samples_table(scores: SampleScores) -> pa.Table:
    """One row per sample, in evaluation order. Columns (T = number of waypoints, k = 1 … T at k · step_s):

        scenario_id                 string
        anchor_frame                int64
        l2_step{k}_m                float64  top-1 error at waypoint k
        ade_m, fde_m                float64  top-1 MAX protocol (mean of L2 at 1, 2, 3 s; L2 at 3 s)
        min_ade_m, min_fde_m        float64  best-of-K
        top1_mode, best_mode        int64    highest-weight mode, smallest-ADE mode
        speed_mps                   float64  ego speed at the anchor
        collides_step{k}            bool     top-1 plan collides at waypoint k
        gt_collides_step{k}         bool     the logged ego does (step not counted)

    The footer holds the format (`SAMPLES_FORMAT`), step_s, K and `STOPPED_SPEED_MPS`.
    """
    steps = scores.top1_l2_m.shape[1]
    columns: dict[str, pa.Array] = {
        "scenario_id": pa.array(list(scores.scenario_ids), type=pa.string()),
        "anchor_frame": pa.array(np.asarray(scores.anchor_frames, dtype=np.int64)),
    }
    for k in range(steps):
        columns[f"l2_step{k + 1}_m"] = pa.array(np.asarray(scores.top1_l2_m[:, k], dtype=np.float64))
    columns.update({
        "ade_m": pa.array(scores.ade_m), "fde_m": pa.array(scores.fde_m),
        "min_ade_m": pa.array(np.asarray(scores.min_ade_m, dtype=np.float64)),
        "min_fde_m": pa.array(np.asarray(scores.min_fde_m, dtype=np.float64)),
        "top1_mode": pa.array(np.asarray(scores.top1_mode, dtype=np.int64)),
        "best_mode": pa.array(np.asarray(scores.best_mode, dtype=np.int64)),
        "speed_mps": pa.array(np.asarray(scores.speed_mps, dtype=np.float64)),
    })
    for prefix, flags in (("collides", scores.collides), ("gt_collides", scores.gt_collides)):
        for k in range(steps):
            columns[f"{prefix}_step{k + 1}"] = pa.array(np.asarray(flags[:, k], dtype=bool))
    table = pa.table(columns)
    return table.replace_schema_metadata({
        _META_FORMAT: SAMPLES_FORMAT.encode(), _META_STEP_S: repr(float(scores.step_s)).encode(),
        _META_NUM_MODES: str(int(scores.num_modes)).encode(), _META_STOPPED: repr(STOPPED_SPEED_MPS).encode(),
    })


def samples_parquet_bytes(scores: SampleScores) -> bytes:
    """`samples_table` as zstd Parquet; equal scores give equal bytes (no timestamps in the file)."""
    sink = pa.BufferOutputStream()
    pq.write_table(samples_table(scores), sink, compression=PARQUET_COMPRESSION, row_group_size=1 << 20)
    data: bytes = sink.getvalue().to_pybytes()
    return data


def write_samples(path: str | Path, scores: SampleScores) -> dict[str, Any]:
    """Write the per-sample file atomically; returns the reference eval.json keeps:
    {"file": name (beside eval.json), "format", "num_rows", "num_bytes", "sha256"}.

    Raises:
        OutputDirError: the file cannot be written.
    """
    path = Path(path)
    data = samples_parquet_bytes(scores)
    atomic_write_bytes(path, data)
    return {"file": path.name, "format": SAMPLES_FORMAT, "num_rows": len(scores.scenario_ids),
            "num_bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def read_samples(path: str | Path, expected_sha256: str | None = None) -> SampleScores:
    """Read a per-sample file back (the inverse of `write_samples`).

    Args:
        path: the eval-samples.parquet.
        expected_sha256: the digest eval.json recorded; a file with other bytes is refused (stale).

    Raises:
        OutputDirError: missing, unreadable, not a SAMPLES_FORMAT file, or other bytes than expected.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise OutputDirError(f"{path}: no per-sample file; rerun `tiwm-bench eval` on its run") from None
    except OSError as exc:
        raise OutputDirError(f"{path}: unreadable ({exc.strerror or exc})") from None
    if expected_sha256 is not None and hashlib.sha256(data).hexdigest() != expected_sha256:
        raise OutputDirError(f"{path}: not the file its eval.json was written with (sha256 differs); "
                             "rerun `tiwm-bench eval` on its run")
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, OSError) as exc:
        raise OutputDirError(f"{path}: unreadable Parquet ({exc})") from None
    meta = table.schema.metadata or {}
    if meta.get(_META_FORMAT) != SAMPLES_FORMAT.encode():
        raise OutputDirError(f"{path}: not a {SAMPLES_FORMAT} file (format {meta.get(_META_FORMAT)!r})")
    try:
        steps = sum(1 for name in table.column_names if name.startswith("l2_step"))

        def stacked(prefix: str, suffix: str = "") -> np.ndarray:
            return np.stack([table.column(f"{prefix}{k + 1}{suffix}").to_numpy(zero_copy_only=False)
                             for k in range(steps)], axis=1)

        def column(name: str) -> np.ndarray:
            values: np.ndarray = table.column(name).to_numpy(zero_copy_only=False)
            return values

        return SampleScores(
            scenario_ids=table.column("scenario_id").to_pylist(), anchor_frames=column("anchor_frame"),
            top1_l2_m=stacked("l2_step", "_m"), min_ade_m=column("min_ade_m"), min_fde_m=column("min_fde_m"),
            collides=stacked("collides_step").astype(bool), gt_collides=stacked("gt_collides_step").astype(bool),
            num_modes=int(meta[_META_NUM_MODES]), step_s=float(meta[_META_STEP_S]), top1_mode=column("top1_mode"),
            best_mode=column("best_mode"), speed_mps=column("speed_mps"),
        )
    except (KeyError, ValueError) as exc:
        raise OutputDirError(f"{path}: missing or malformed column ({exc})") from None


def lookup_planner(scenario_ids: list[str], anchor_frames: np.ndarray, modes_xy_m: np.ndarray,
                   mode_weights: np.ndarray) -> Planner:
    """A planner that returns precomputed predictions, keyed by (scenario_id, anchor frame).

    Args:
        scenario_ids: (S,) and anchor_frames (S,): the key of each prediction.
        modes_xy_m: (S, K, T, 2); mode_weights: (S, K).

    The planner raises MetricInputError for a sample that has no prediction.
    """
    position = {(sid, int(a)): i for i, (sid, a) in enumerate(zip(scenario_ids, anchor_frames, strict=True))}

    def planner(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec) -> tuple[np.ndarray, np.ndarray]:
        sid = scenario.meta.scenario_id
        try:
            rows = np.array([position[(sid, int(a))] for a in anchors], dtype=np.int64)
        except KeyError as exc:
            raise MetricInputError(f"scenario {sid}: no prediction for anchor frame {exc.args[0][1]}") from None
        return modes_xy_m[rows], mode_weights[rows]

    return planner


def single_plan(plan_xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One plan per sample (S, T, 2) as the planner's (S, 1, T, 2) modes with weight 1."""
    plan = np.asarray(plan_xy_m, dtype=np.float64)
    return plan[:, None], np.ones((plan.shape[0], 1))


def baseline_planner(baseline: Baseline) -> Planner:
    """A `tiwm_bench.planners.baselines` function as a planner (one mode)."""

    def planner(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec) -> tuple[np.ndarray, np.ndarray]:
        return single_plan(baseline(scenario.ego, anchors, spec))

    return planner

