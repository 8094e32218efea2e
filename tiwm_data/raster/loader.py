"""PyTorch access to samples (`RasterSampleDataset`): rasters of frames t-1.5 … t and t+0.5 s and the
ego targets, from the raster cache or rasterized on the fly in the worker (docs/raster.md)."""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, TypeAlias, get_args

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from tiwm_data.core.errors import ConfigError, DatasetError
from tiwm_data.dataset.reader import Dataset, open_dataset
from tiwm_data.dataset.samples import (
    SampleSpec,
    future_frame_indices,
    history_frame_indices,
    input_frame_indices,
    poses_in_anchor_frame,
    sample_anchor_frames,
)
from tiwm_data.dataset.tables import scenarios_from_tables
from tiwm_data.raster.cache_format import decode_frames, open_raster_cache, packed_frames
from tiwm_data.raster.config import RasterConfig, view_frame_indices
from tiwm_data.raster.rasterize import ScenarioRasterizer

#: Where rasters come from: the cache if one is built, else on the fly ("auto"), only the cache, or never.
RasterSource: TypeAlias = Literal["auto", "cache", "onthefly"]
SOURCES: Final[tuple[RasterSource, ...]] = get_args(RasterSource)
#: Which scenarios' samples a loader serves: one split, or every scenario.
SampleSplit: TypeAlias = Literal["train", "val", "all"]
SPLITS: Final[tuple[SampleSplit, ...]] = get_args(SampleSplit)


@dataclass
class _ProcessState:
    """What one process (the main one, or a DataLoader worker) opened for itself, on first use.

    Attributes:
        pid: the process that opened it.
        index: from the cache, (scenario_id, frame_index, view_frame_index) -> position in `blobs`.
        blobs: from the cache, every frame's compressed bytes.
        dataset: on the fly, the opened dataset.
        parts: on the fly, part index -> scenario_id -> rasterizer, least recently used first.
    """

    pid: int
    index: dict[tuple[str, int, int], int] = field(default_factory=dict)
    blobs: list[bytes] = field(default_factory=list)
    dataset: Dataset | None = None
    parts: OrderedDict[int, dict[str, ScenarioRasterizer]] = field(default_factory=OrderedDict)


class RasterSampleDataset(TorchDataset[dict[str, torch.Tensor]]):
    """Samples of one split of a tiwm dataset.

    It is map-style with a fixed order, so it works with `DataLoader(num_workers > 0)` and
    `DistributedSampler`: files are opened lazily in each process. On the fly, a worker rasterizes
    from the scenarios of the parts it has read (kept in memory), so its first pass over the data is
    slow; prefer the cache for training. Both give identical arrays.

        ds = RasterSampleDataset("data/synth", split="train")      # tiwm6 256x256, cache if present
        x = ds[0]   # {"rasters": (5, 6, 256, 256) uint8, "target_poses": (6, 3), "history_poses": (4, 3), ...}

    Item (dict of tensors):
        rasters: (history_frames + 1, C, H, W), frames t-1.5, t-1.0, t-0.5, t and t+0.5 s (the
            last is the target of the intent loss), each drawn in the ego frame `input_views` names
            (the config's `history_frame`), channels first for both layouts. tiwm6 is
            uint8 {0, 1} (4x less to copy between workers than float: call `.float()` on the
            device), nuplan4 float32 as nuPlan makes it; `float_rasters=True` gives float32 always,
            `packed=True` (tiwm6) gives the bits packed along W, uint8 (…, W // 8), 8x less again:
            expand them on the device with `unpack_rasters`.
        history_poses: float32 (history_frames, 3), ego rear-axle x_m, y_m, heading_rad at
            t-1.5 … t in the ego frame at t (the last row is zeros).
        target_poses: float32 (future_steps, 3), the same at t+0.5 … t+3.0 s.
        index: int64 scalar, the sample's position (see `scenario_ids`, `anchor_frames`).

    Args (all but `path` and `split` keyword-only: callers name the one or two they set):
        path: dataset directory.
        split: "train", "val" or "all".
        config: raster config (default tiwm6, 256 px, 0.5 m/px).
        source: "auto" (cache if built, else on the fly), "cache" (error if missing) or "onthefly".
        spec: sample spec (history, future, stride).
        float_rasters: return float32 rasters for tiwm6 too.
        packed: return tiwm6 rasters with their bits packed along W (see `unpack_rasters`).
        parts_in_memory: on the fly, how many dataset parts a worker keeps rasterizers for
            (None: all it has seen, about 0.6 MB per scenario).
    """

    def __init__(self, path: str | Path, split: SampleSplit = "train", *, config: RasterConfig | None = None,
                 source: RasterSource = "auto", spec: SampleSpec = SampleSpec(), float_rasters: bool = False,
                 packed: bool = False, parts_in_memory: int | None = None) -> None:
        if split not in SPLITS:
            raise ConfigError(f"split: {split!r} is not one of {SPLITS}")
        if source not in SOURCES:
            raise ConfigError(f"source: {source!r} is not one of {SOURCES}")
        self.path = Path(path)
        self.config = config if config is not None else RasterConfig()
        self.spec = spec
        dataset = open_dataset(self.path)
        cache = open_raster_cache(dataset, self.config, spec) if source != "onthefly" else None
        if source == "cache" and cache is None:
            raise DatasetError(f"{self.path}: no raster cache for layout {self.config.layout} "
                               f"(config {self.config.config_hash()[:12]}); run `tiwm-data raster {self.path}`")
        self.source: RasterSource = "cache" if cache is not None else "onthefly"
        self._cache = cache
        # Every file a worker will read is checked here, in the main process: a corrupt part is one
        # clean error before training starts, not an exception inside a DataLoader worker (workers
        # forked from this process do not hash again).
        if cache is not None:
            cache.verify()
        else:
            dataset.verify()
        self._parts_in_memory = parts_in_memory
        self._float = float_rasters or self.config.layout != "tiwm6"
        if packed and (self._float or self.config.shape[-1] % 8):
            raise ConfigError("packed: only for tiwm6 uint8 rasters whose width is a multiple of 8")
        self._packed = packed
        self._build_index(dataset, split)
        self._state: _ProcessState | None = None

    def _build_index(self, dataset: Dataset, split: SampleSplit) -> None:
        scen = dataset.read_table("scenarios", columns=["scenario_id", "num_frames", "split"]).to_pydict()
        rows_per_part = [r.num_rows for r in dataset.part_records("scenarios")]
        part_of = np.repeat(np.arange(len(rows_per_part)), rows_per_part)
        ego = dataset.read_table("ego", columns=["x_world_m", "y_world_m", "heading_world_rad"])
        x, y, h = (ego[c].to_numpy() for c in ("x_world_m", "y_world_m", "heading_world_rad"))
        starts = np.concatenate([[0], np.cumsum(scen["num_frames"])])
        ids, parts, anchors, history, targets = [], [], [], [], []
        for i, (sid, n, s) in enumerate(zip(scen["scenario_id"], scen["num_frames"], scen["split"], strict=True)):
            if split != "all" and s != split:
                continue
            a = sample_anchor_frames(int(n), self.spec)
            if a.size == 0:
                continue
            sl = slice(starts[i], starts[i + 1])
            past = history_frame_indices(a, self.spec)
            future = future_frame_indices(a, self.spec)
            history.append(poses_in_anchor_frame(x[sl], y[sl], h[sl], a, past))
            targets.append(poses_in_anchor_frame(x[sl], y[sl], h[sl], a, future))
            ids.extend([sid] * a.size)
            parts.extend([int(part_of[i])] * a.size)
            anchors.append(a)
        if not anchors:
            raise DatasetError(f"{self.path}: split {split!r} has no samples")
        self.scenario_ids: list[str] = ids
        self.parts = np.array(parts, np.int64)
        self.anchor_frames = np.concatenate(anchors)
        self.history_poses = np.concatenate(history).astype(np.float32)
        self.target_poses = np.concatenate(targets).astype(np.float32)

    def __len__(self) -> int:
        return len(self.anchor_frames)

    def input_frames(self, index: int) -> np.ndarray:
        """Frame indices of the sample's rasters, (history_frames + 1,)."""
        return input_frame_indices(int(self.anchor_frames[index]), self.spec)

    def input_views(self, index: int) -> np.ndarray:
        """The frame in whose ego frame each of the sample's rasters is drawn, (history_frames + 1,)."""
        return view_frame_indices(int(self.anchor_frames[index]), self.spec, self.config.history_frame)

    def rasters(self, index: int) -> np.ndarray:
        """The sample's frames as the rasterizer makes them: (history_frames + 1, *frame shape)."""
        state = self._process_state()
        frames, views = self.input_frames(index), self.input_views(index)
        sid = self.scenario_ids[index]
        if self.source == "cache":
            return self._cached_rasters(state, sid, frames, views)
        rasters = self._rasterizer(state, int(self.parts[index]), sid).frames(frames, views)
        return np.packbits(rasters, axis=-1) if self._packed else rasters

    def _cached_rasters(self, state: _ProcessState, scenario_id: str, frames: np.ndarray,
                        views: np.ndarray) -> np.ndarray:
        cache = self._cache
        assert cache is not None  # source "cache"
        positions = []
        for frame, view in zip(frames, views, strict=True):
            position = state.index.get((scenario_id, int(frame), int(view)))
            if position is None:
                seen_from = "" if view == frame else f" seen from frame {int(view)}"
                raise DatasetError(f"{cache.path}: raster cache has no frame {int(frame)}{seen_from} of scenario "
                                   f"{scenario_id!r}; re-run `tiwm-data raster --overwrite`")
            positions.append(position)
        blobs = [state.blobs[p] for p in positions]
        try:
            if self._packed:
                return packed_frames(blobs, cache.frame_shape)
            return decode_frames(blobs, cache.encoding, cache.frame_shape)
        except (OSError, ValueError) as exc:  # zstd: corrupt or wrong-size frame (its checksum matched)
            file = cache.part_of_blob(positions[0])  # one scenario: all its frames are in one part
            raise DatasetError(f"{file}: a raster of scenario {scenario_id!r} (frames {frames.tolist()}) does "
                               f"not decode ({' '.join(str(exc).split())}); re-run `tiwm-data raster "
                               "--overwrite`") from None

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range [0, {len(self)})")
        raw = self.rasters(index)
        if self.config.layout == "nuplan4":  # nuPlan's rasters are HWC; models want CHW
            raw = raw.transpose(0, 3, 1, 2)
        return {
            "rasters": torch.from_numpy(np.ascontiguousarray(raw, dtype=np.float32 if self._float else np.uint8)),
            "history_poses": torch.from_numpy(self.history_poses[index]),
            "target_poses": torch.from_numpy(self.target_poses[index]),
            "index": torch.tensor(index, dtype=torch.int64),
        }

    # Per-process state: loaded on first use, so DataLoader workers open their own files.
    def _process_state(self) -> _ProcessState:
        if self._state is None or self._state.pid != os.getpid():
            state = _ProcessState(os.getpid())
            if self._cache is not None:
                state.index, state.blobs = self._cache.load()
            else:
                state.dataset = open_dataset(self.path)
            self._state = state
        return self._state

    def _rasterizer(self, state: _ProcessState, part: int, scenario_id: str) -> ScenarioRasterizer:
        parts = state.parts
        if part not in parts:
            assert state.dataset is not None  # on the fly
            scenarios = scenarios_from_tables(state.dataset.read_part(part))
            parts[part] = {s.meta.scenario_id: ScenarioRasterizer(s, self.config) for s in scenarios}
            while self._parts_in_memory is not None and len(parts) > self._parts_in_memory:
                parts.popitem(last=False)
        parts.move_to_end(part)
        return parts[part][scenario_id]

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_state"] = None  # workers load their own
        return state


def unpack_rasters(packed: torch.Tensor) -> torch.Tensor:
    """Expand rasters from `RasterSampleDataset(packed=True)`: uint8 (..., W // 8) -> uint8 (..., W)
    of {0, 1}, on whatever device the tensor is (bits MSB first, as numpy.packbits)."""
    shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8)
    bits = (packed.unsqueeze(-1) >> shifts) & 1
    return bits.flatten(-2)
