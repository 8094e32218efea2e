"""Score any planner on a dataset split: every SPEC §8 metric from one pass over the scenarios.

A planner is a function `(scenario, anchors, spec) -> (modes_xy_m, mode_weights)`:

    modes_xy_m    float64 (S, K, T, 2)  K candidate plans of rear-axle x_m, y_m at t+0.5 … t+3.0 s
                                        in the ego frame at each anchor t (K = 1 for single plans)
    mode_weights  float64 (S, K)        the planner's confidence; the MAX/AVG tables score the
                                        highest-weight mode, minADE_K / minFDE_K all K

`evaluate_planner` walks the split scenario by scenario (one scenario's agents in memory at a
time), computes the logged future poses and the logged agent boxes at the same instants, and
keeps only per-sample errors and collision flags. TIWM runs are scored by `predict_run`
(batched inference over the raster loader) followed by a planner that looks its predictions up.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from tiwm_bench.baselines import Baseline
from tiwm_bench.collision import collision_rates, ego_box_collisions, planned_headings_rad
from tiwm_bench.metrics import MetricInputError, mean_std, per_mode_l2_m, per_step_l2_m, summarize_l2
from tiwm_data.dataset import Dataset
from tiwm_data.samples import (
    SampleSpec,
    future_frame_indices,
    future_poses_in_ego_frame_batch,
    sample_anchor_frames,
    to_anchor_frame,
)
from tiwm_data.scenario import Scenario

__all__ = ["AgentBoxes", "Planner", "SampleScores", "baseline_planner", "evaluate_planner", "future_agent_boxes",
           "lookup_planner", "single_plan", "split_scenarios"]

Planner = Callable[[Scenario, np.ndarray, SampleSpec], tuple[np.ndarray, np.ndarray]]


def split_scenarios(dataset: Dataset, split: str) -> Iterator[Scenario]:
    """The dataset's scenarios of `split` ("train", "val" or "all"), part by part, in table order."""
    for scenario in dataset.iter_scenarios():
        if split == "all" or scenario.meta.split == split:
            yield scenario


@dataclass(frozen=True)
class AgentBoxes:
    """Logged agent boxes at each sample's future waypoint instants, padded to A per step.

    Every array has shape (S, T, A), in the ego frame at each sample's anchor; `valid` is False on
    padding. Agents of every category count (a plan through a parked car or a pedestrian collides).
    """

    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    valid: np.ndarray


def future_agent_boxes(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec = SampleSpec()) -> AgentBoxes:
    """The agent boxes logged at t+step_s … t+T·step_s for each anchor t, in the ego frame at t."""
    agents, ego = scenario.agents, scenario.ego
    frames = future_frame_indices(anchors, spec)  # (S, T)
    # Agent rows are sorted by frame: rows of frame f are [first[f], first[f + 1]).
    first = np.searchsorted(agents.frame_index, np.arange(len(ego) + 1), side="left")
    start, count = first[frames], first[frames + 1] - first[frames]
    width = int(count.max()) if count.size else 0
    slot = np.arange(width)
    valid = slot < count[..., None]  # (S, T, A)
    rows = np.where(valid, start[..., None] + slot, 0)
    x_m, y_m, heading_rad = to_anchor_frame(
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

    def summary(self) -> dict[str, Any]:
        """JSON-ready: every protocol (see `PlanningMetrics`), best-of-K and collision rates."""
        out = summarize_l2(self.top1_l2_m, self.step_s).to_dict()
        min_ade, min_fde = mean_std(self.min_ade_m, "min_ade_m"), mean_std(self.min_fde_m, "min_fde_m")
        out.update({
            "num_modes": self.num_modes,
            "min_ade_m": {"mean": min_ade.mean, "std": min_ade.std},
            "min_fde_m": {"mean": min_fde.mean, "std": min_fde.std},
            "collision": collision_rates(self.collides, self.gt_collides, step_s=self.step_s).to_dict(),
        })
        return out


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

    Raises:
        MetricInputError: no sample at all, a planner output of the wrong shape, or non-finite plans.
    """
    ids: list[str] = []
    anchors_all, l2_all, min_ade, min_fde, collides, gt_collides = [], [], [], [], [], []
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
        top1 = modes[np.arange(anchors.size), weights.argmax(axis=1)]
        per_mode = per_mode_l2_m(modes, gt[..., :2])  # (S, K, T)
        boxes = future_agent_boxes(scenario, anchors, own)
        box_args = (boxes.x_m, boxes.y_m, boxes.heading_rad, boxes.length_m, boxes.width_m, boxes.valid)
        ids.extend([sid] * anchors.size)
        anchors_all.append(anchors)
        l2_all.append(per_step_l2_m(top1, gt[..., :2]))
        min_ade.append(per_mode.mean(axis=2).min(axis=1))
        min_fde.append(per_mode[:, :, -1].min(axis=1))
        collides.append(ego_box_collisions(top1, planned_headings_rad(top1), *box_args))
        gt_collides.append(ego_box_collisions(gt[..., :2], gt[..., 2], *box_args))
    if not ids:
        needed = spec.history_span_frames + spec.future_span_frames + 1
        raise MetricInputError(f"scenarios: no samples to score in {num_scenarios} scenarios "
                               f"(a sample needs {needed} frames)")
    return SampleScores(
        scenario_ids=ids, anchor_frames=np.concatenate(anchors_all), top1_l2_m=np.concatenate(l2_all),
        min_ade_m=np.concatenate(min_ade), min_fde_m=np.concatenate(min_fde),
        collides=np.concatenate(collides), gt_collides=np.concatenate(gt_collides),
        num_modes=int(num_modes), step_s=float(spec.step_s),
    )


def lookup_planner(scenario_ids: list[str], anchor_frames: np.ndarray, modes_xy_m: np.ndarray,
                   mode_weights: np.ndarray) -> Planner:
    """A planner that returns precomputed predictions, keyed by (scenario_id, anchor frame).

    Args:
        scenario_ids: (S,) and anchor_frames (S,): the key of each prediction.
        modes_xy_m: (S, K, T, 2); mode_weights: (S, K).

    The planner raises MetricInputError for a sample that has no prediction.
    """
    position = {(sid, int(a)): i for i, (sid, a) in enumerate(zip(scenario_ids, anchor_frames))}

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
    """A `tiwm_bench.baselines` function as a planner (one mode)."""

    def planner(scenario: Scenario, anchors: np.ndarray, spec: SampleSpec) -> tuple[np.ndarray, np.ndarray]:
        return single_plan(baseline(scenario.ego, anchors, spec))

    return planner

