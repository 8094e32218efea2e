"""Pictures a person can read: one raster frame with the ego's past and 3 s future on top, or the
five frames of a sample side by side. Used by `tiwm-data show`."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from tiwm_data.core.errors import ConfigError, DatasetError  # noqa: E402
from tiwm_data.dataset.reader import Dataset  # noqa: E402
from tiwm_data.dataset.samples import SampleSpec, input_frame_indices, poses_in_anchor_frame  # noqa: E402
from tiwm_data.dataset.scenario import Scenario  # noqa: E402
from tiwm_data.dataset.tables import scenarios_from_tables  # noqa: E402
from tiwm_data.raster.config import RasterConfig, view_frame_indices  # noqa: E402
from tiwm_data.raster.rasterize import ScenarioRasterizer, pixel_from_ego  # noqa: E402
from tiwm_data.storage.writer import atomic_write_bytes  # noqa: E402

# (label, RGB) per drawn layer, bottom to top
_Style = dict[str, tuple[str, tuple[float, float, float]]]
_AGENTS, _EGO = ("agents", (0.15, 0.35, 0.85)), ("ego", (0.10, 0.65, 0.20))
_TIWM6_STYLE: _Style = {
    "LANE": ("lane", (0.80, 0.80, 0.80)),
    "INTERSECTION": ("intersection", (0.68, 0.80, 0.95)),
    "CROSSWALK": ("crosswalk", (1.00, 0.76, 0.25)),
    "STOP_LINE": ("stop line", (0.90, 0.25, 0.25)),
    "agents": _AGENTS,
    "ego": _EGO,
}
_NUPLAN4_STYLE: _Style = {
    "roadmap_1": ("roadmap 1.0 (lane, intersection)", (0.80, 0.80, 0.80)),
    "roadmap_05": ("roadmap 0.5 (stop line, crosswalk)", (0.90, 0.25, 0.25)),
    "baseline_paths": ("baseline paths", (0.55, 0.70, 0.95)),
    "agents": _AGENTS,
    "ego": _EGO,
}
_PAST_COLOUR, _FUTURE_COLOUR = (0.45, 0.10, 0.55), (0.95, 0.40, 0.00)


def find_scenario(dataset: Dataset, scenario_id: str) -> Scenario:
    """Load one scenario by id (reads only its part)."""
    ids = dataset.read_table("scenarios", columns=["scenario_id"])["scenario_id"].to_pylist()
    if scenario_id not in ids:
        raise DatasetError(f"{dataset.path}: no scenario {scenario_id!r} (e.g. {', '.join(ids[:3])}; "
                           f"`tiwm-data info` lists the dataset)")
    row = ids.index(scenario_id)
    ends = np.cumsum([r.num_rows for r in dataset.part_records("scenarios")])
    part = int(np.searchsorted(ends, row, side="right"))
    return next(s for s in scenarios_from_tables(dataset.read_part(part)) if s.meta.scenario_id == scenario_id)


def _layers(raster: np.ndarray, config: RasterConfig) -> tuple[dict[str, np.ndarray], _Style]:
    """Boolean (H, W) mask per drawn layer, and the style table they use."""
    if config.layout == "nuplan4":  # HWC: ego, agents, roadmap {0.5, 1.0}, baseline paths
        masks = {"roadmap_1": raster[..., 2] >= 1.0, "roadmap_05": raster[..., 2] == 0.5,
                 "baseline_paths": raster[..., 3] > 0, "agents": raster[..., 1] > 0, "ego": raster[..., 0] > 0}
        return masks, _NUPLAN4_STYLE
    return {name: raster[i] > 0 for i, name in enumerate(config.channels)}, _TIWM6_STYLE


def colour_image(raster: np.ndarray, config: RasterConfig) -> np.ndarray:
    """RGB float (H, W, 3) of one frame: white background, each layer in its colour."""
    masks, style = _layers(raster, config)
    image = np.ones((*next(iter(masks.values())).shape, 3))
    for name, (_, rgb) in style.items():
        image[masks[name]] = rgb
    return image


def _legend_handles(config: RasterConfig) -> list[Artist]:
    style = _NUPLAN4_STYLE if config.layout == "nuplan4" else _TIWM6_STYLE
    handles: list[Artist] = [Patch(color=rgb, label=label) for label, rgb in style.values()]
    handles += [Line2D([], [], color=_PAST_COLOUR, marker="o", ms=3, label="ego past 1.5 s"),
                Line2D([], [], color=_FUTURE_COLOUR, marker="o", ms=3, label="ego future 3 s")]
    return handles


def _trajectory_px(scenario: Scenario, frame: int, frames: np.ndarray, config: RasterConfig) -> np.ndarray:
    ego = scenario.ego
    poses = poses_in_anchor_frame(ego.x_world_m, ego.y_world_m, ego.heading_world_rad,
                                  np.array([frame]), frames[None, :])[0]
    m = pixel_from_ego(config)
    points_px: np.ndarray = poses[:, :2] @ m[:2, :2].T + m[:2, 2]
    return points_px


def _check_frames(scenario: Scenario, frames: np.ndarray) -> None:
    n = scenario.meta.num_frames
    if frames.min() < 0 or frames.max() >= n:
        raise ConfigError(f"frame: needs frames {int(frames.min())}..{int(frames.max())} but scenario "
                          f"{scenario.meta.scenario_id} has frames 0..{n - 1}")


def render_frame(scenario: Scenario, frame: int, config: RasterConfig, spec: SampleSpec = SampleSpec()) -> Figure:
    """One frame with the ego's past 1.5 s and next 3 s (20 Hz line, dots every 0.5 s)."""
    _check_frames(scenario, np.array([frame]))
    n = scenario.meta.num_frames
    raster = ScenarioRasterizer(scenario, config).frame(frame)
    fig, ax = plt.subplots(figsize=(7.5, 6.2), dpi=130)
    ax.imshow(colour_image(raster, config), interpolation="nearest")
    step = spec.step_frames
    past = np.arange(max(0, frame - spec.history_span_frames), frame + 1)
    future = np.arange(frame, min(n, frame + spec.future_span_frames + 1))
    for frames, colour in ((past, _PAST_COLOUR), (future, _FUTURE_COLOUR)):
        px = _trajectory_px(scenario, frame, frames, config)
        ax.plot(px[:, 0], px[:, 1], color=colour, lw=1.5)
        dots = (frames - frame) % step == 0
        ax.plot(px[dots, 0], px[dots, 1], "o", color=colour, ms=3)
    meta = scenario.meta
    ax.set_title(f"{meta.scenario_id}  frame {frame} (t = {frame * meta.frame_interval_us / 1e6:.2f} s)\n"
                 f"{meta.scenario_type}  ·  {config.layout} {config.size_px}px @ {config.resolution_m_per_px} m/px",
                 fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(handles=_legend_handles(config), loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.tight_layout()
    return fig


def render_sample_strip(scenario: Scenario, anchor: int, config: RasterConfig,
                        spec: SampleSpec = SampleSpec()) -> Figure:
    """The five frames of the sample at `anchor`: t-1.5, t-1.0, t-0.5, t (inputs) and t+0.5 s (intent target),
    each in the ego frame the config's `history_frame` draws it in."""
    step = spec.step_frames
    frames = input_frame_indices(anchor, spec)
    _check_frames(scenario, np.concatenate([frames, [anchor + spec.future_span_frames]]))
    views = view_frame_indices(anchor, spec, config.history_frame)
    rasters = ScenarioRasterizer(scenario, config).frames(frames, views)
    fig, axes = plt.subplots(1, len(frames), figsize=(3.0 * len(frames) + 1.6, 3.4), dpi=120)
    for ax, raster, f in zip(axes, rasters, frames, strict=True):
        ax.imshow(colour_image(raster, config), interpolation="nearest")
        offset_s = (f - anchor) * scenario.meta.frame_interval_us / 1e6
        ax.set_title(("t" if f == anchor else f"t{offset_s:+.1f} s") + (" (target)" if f > anchor else ""), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    future = _trajectory_px(scenario, anchor, anchor + np.arange(0, spec.future_steps + 1) * step, config)
    axes[spec.history_frames - 1].plot(future[:, 0], future[:, 1], "o-", color=_FUTURE_COLOUR, ms=3, lw=1.2)
    drawn = "history in the ego frame at t" if config.history_frame == "anchor" else "each frame in its own ego frame"
    fig.suptitle(f"{scenario.meta.scenario_id}  sample at frame {anchor}  ·  {scenario.meta.scenario_type}  ·  {drawn}",
                 fontsize=9)
    axes[-1].legend(handles=_legend_handles(config), loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7,
                    frameon=False)
    fig.tight_layout()
    return fig


def save_png(fig: Figure, path: Path) -> None:
    """Write a figure as PNG atomically (no half-written picture on failure)."""
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(Path(path), buffer.getvalue())
