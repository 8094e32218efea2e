"""BEV rasters of one scenario frame in the tiwm6 layout and nuPlan's RasterFeatureBuilder layout
(`ScenarioRasterizer`); the frames, pixel conventions and OpenCV's coverage rule are in docs/raster.md."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import cv2
import numpy as np
import shapely

from tiwm_data.core.boxes import box_corners
from tiwm_data.core.geometry import ego_from_world, world_from_body
from tiwm_data.dataset.scenario import MapFeature, Scenario
from tiwm_data.raster.config import TIWM6_MAP_LAYERS, RasterConfig

#: Fractional bits of tiwm6 fixed-point vertices (1/4096 px, as nuPlan's roadmap).
TIWM6_SHIFT_BITS: Final[int] = 12
#: nuPlan's bit shifts: roadmap polygons, baseline polylines, agent boxes (nuplan-devkit.md §1.5).
NUPLAN_MAP_SHIFT_BITS: Final[int] = 12
NUPLAN_BASELINE_SHIFT_BITS: Final[int] = 13
NUPLAN_AGENT_SHIFT_BITS: Final[int] = 9

#: nuPlan's `map_align_transform`: scipy `Rotation.from_euler('z', 90, degrees=True).as_matrix()`
#: cast to float32. scipy's cos(90 deg) comes out as 2**-52, not 0; kept so the roadmap and
#: baseline coordinates round exactly as nuPlan's do.
_NUPLAN_MAP_ALIGN: Final[np.ndarray] = np.array(
    [[2.0**-52, -1.0, 0.0], [1.0, 2.0**-52, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32
)

_BASELINE_LANE_LAYERS: Final[tuple[str, ...]] = ("LANE", "LANE_CONNECTOR")


# -- transforms ----------------------------------------------------------------------------------


def pixel_from_ego(config: RasterConfig) -> np.ndarray:
    """Affine matrix (3, 3) float64 mapping ego (x forward, y left, 1) in metres to continuous
    pixel (col, row, 1) in the frame where the rear axle is drawn.

    tiwm6: the rear axle sits at the image centre ((W - 1)/2, (H - 1)/2) = (127.5, 127.5) at 256 px:
        col = (W - 1)/2 - y / res,  row = (H - 1)/2 - x / res.
    nuplan4: nuPlan's agents layer (the rear axle at col W/2 = 112, row H/2 - 1 = 111 at 224 px,
    after its vertical flip). nuPlan's ego rectangle is centred one row lower (row 112) and its map
    layers 2.92 px lower still (referenced to the box centre); see `ScenarioRasterizer`.
    Use this to draw ego-frame points (e.g. a planned trajectory) on top of a raster.
    """
    res = config.resolution_m_per_px
    size = float(config.size_px)  # type: ignore[arg-type]
    if config.layout == "tiwm6":
        col0 = row0 = (size - 1.0) / 2.0
    else:
        col0, row0 = size / 2.0, size / 2.0 - 1.0
    return np.array([[0.0, -1.0 / res, col0], [-1.0 / res, 0.0, row0], [0.0, 0.0, 1.0]])


def _apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply an affine (3, 3) matrix to points (..., 2); returns (..., 2) float64."""
    applied: np.ndarray = points @ matrix[:2, :2].T + matrix[:2, 2]
    return applied


# -- scenario preparation ------------------------------------------------------------------------


class _Polygons:
    """Polygons of one group of layers with their vertices concatenated.

    Attributes:
        vertices_world_m: (V, 2) float64, all rings one after the other.
        starts: (F + 1,) int64 ring boundaries into `vertices_world_m`.
        bbox_world_m: (F, 4) float64 min x, min y, max x, max y of each ring.
        group: (F,) int64 which group (channel or draw pass) a ring belongs to.
        geometries: (F,) shapely Polygons (nuplan4 only needs them for its map query).
    """

    def __init__(self, rings: Sequence[np.ndarray], group: Sequence[int], with_geometry: bool) -> None:
        self.starts = np.zeros(len(rings) + 1, dtype=np.int64)
        self.starts[1:] = np.cumsum([len(ring) for ring in rings])
        self.vertices_world_m = np.concatenate(rings) if rings else np.zeros((0, 2))
        self.bbox_world_m = (
            np.array([np.concatenate([ring.min(axis=0), ring.max(axis=0)]) for ring in rings])
            if rings
            else np.zeros((0, 4))
        )
        self.group = np.asarray(group, dtype=np.int64)
        # (V, 3) [x, y, 1]: nuPlan multiplies homogeneous coordinates, built once here.
        self.homogeneous_world = _homogeneous(self.vertices_world_m)
        self.geometries = np.array([shapely.Polygon(ring) for ring in rings], dtype=object) if with_geometry else None
        self.tree = shapely.STRtree(self.geometries) if with_geometry and rings else None

    def __len__(self) -> int:
        return len(self.group)

    def in_bbox(self, bbox_world_m: np.ndarray) -> np.ndarray:
        """Indices (sorted) of rings whose bbox overlaps the (4,) bbox min x, min y, max x, max y."""
        b = self.bbox_world_m
        hit = (b[:, 0] <= bbox_world_m[2]) & (b[:, 2] >= bbox_world_m[0])
        hit &= (b[:, 1] <= bbox_world_m[3]) & (b[:, 3] >= bbox_world_m[1])
        return np.flatnonzero(hit)


class ScenarioRasterizer:
    """Rasterizes frames of one scenario; what all frames share is prepared in the constructor.

    `frame(k)` returns an array of `config.shape` and `config.dtype`:
        tiwm6: uint8 (6, H, W), values {0, 1}, channels ego, agents, LANE, INTERSECTION,
            STOP_LINE, CROSSWALK.
        nuplan4: float32 (H, W, 4), channels ego {0, 1}, agents {0, 1}, roadmap (the configured
            values, nuPlan's {0, 0.5, 1}), baseline paths {0, 1}.
    `frames(ks)` stacks several frames: (len(ks), *config.shape).

    Both layouts put the ego heading up and ego-left on image-left; tiwm6 maps every layer with
    `pixel_from_ego(config) @ ego_from_world(...)`, nuplan4 with nuPlan's own transforms, which do not
    agree between layers (docs/raster.md). One rasterizer is not thread-safe (it reuses scratch
    images): use one per worker.
    """

    def __init__(self, scenario: Scenario, config: RasterConfig | None = None) -> None:
        self.config = config if config is not None else RasterConfig()
        self.num_frames = len(scenario.ego)
        ego = scenario.ego
        self._ego_x = np.asarray(ego.x_world_m, dtype=np.float64)
        self._ego_y = np.asarray(ego.y_world_m, dtype=np.float64)
        self._ego_heading = np.asarray(ego.heading_world_rad, dtype=np.float64)

        # Agent rows are sorted by frame (Scenario invariant): frame k is rows [_row0[k], _row0[k+1]).
        agents = scenario.agents
        frame_index = np.asarray(agents.frame_index, dtype=np.int64)
        if np.any(np.diff(frame_index) < 0):
            raise ValueError("ScenarioRasterizer: agents.frame_index must be sorted (Scenario.validate checks it)")
        self._row0 = np.searchsorted(frame_index, np.arange(self.num_frames + 1), side="left")
        self._agent_pose = np.stack(
            [np.asarray(agents.x_world_m, np.float64), np.asarray(agents.y_world_m, np.float64),
             np.asarray(agents.heading_world_rad, np.float64)], axis=1
        ).reshape(-1, 3)
        self._agent_size = np.stack(
            [np.asarray(agents.length_m, np.float64), np.asarray(agents.width_m, np.float64)], axis=1
        ).reshape(-1, 2)

        size = int(self.config.size_px)  # type: ignore[arg-type]
        if self.config.layout == "tiwm6":
            self._prepare_tiwm6(scenario.map_features, size)
        else:
            self._prepare_nuplan4(scenario.map_features, size)

    # -- public ----------------------------------------------------------------------------------

    def frame(self, frame_index: int) -> np.ndarray:
        """The raster of frame `frame_index`, shape `config.shape`, dtype `config.dtype`."""
        raster: np.ndarray = self.frames([frame_index])[0]
        return raster

    def frames(self, frame_indices: Sequence[int] | np.ndarray,
               view_indices: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """Rasters of several frames, shape (len(frame_indices), *config.shape). Frame k is drawn in the
        ego frame of frame `view_indices[k]` (default: its own; another is a tiwm6 option, see
        `config.view_frame_indices`): the map and agents around that pose, the ego box at frame k's."""
        indices = np.asarray(frame_indices, dtype=np.int64).reshape(-1)
        views = indices if view_indices is None else np.asarray(view_indices, dtype=np.int64).reshape(-1)
        if views.shape != indices.shape:
            raise ValueError(f"view_indices: {views.size} views for {indices.size} frames")
        both = np.concatenate([indices, views])
        bad = both[(both < 0) | (both >= self.num_frames)]
        if bad.size:
            raise IndexError(f"frame index {int(bad[0])} is outside [0, {self.num_frames}) of this scenario")
        if self.config.layout != "tiwm6" and np.any(views != indices):
            raise ValueError("ScenarioRasterizer: nuplan4 draws every frame around its own ego pose")
        out = np.zeros((len(indices), *self.config.shape), dtype=self.config.dtype)
        for slot, (k, view) in enumerate(zip(indices, views, strict=True)):
            if self.config.layout == "tiwm6":
                self._draw_tiwm6(int(k), out[slot], int(view))
            else:
                self._draw_nuplan4(int(k), out[slot])
        return out

    # -- tiwm6 -----------------------------------------------------------------------------------

    def _prepare_tiwm6(self, features: Sequence[MapFeature], size: int) -> None:
        config = self.config
        channel_of_layer = {layer: 2 + i for i, layer in enumerate(TIWM6_MAP_LAYERS)}
        if config.lane_includes_connectors:
            channel_of_layer["LANE_CONNECTOR"] = channel_of_layer["LANE"]
        chosen = [f for f in features if f.layer in channel_of_layer]
        self._map = _Polygons(
            [np.asarray(f.coords_world_m, np.float64) for f in chosen],
            [channel_of_layer[f.layer] for f in chosen],
            with_geometry=False,
        )
        # Box corners of every agent row in world coordinates, (N, 4, 2): per frame only a matrix
        # product remains.
        pose, box = self._agent_pose, self._agent_size
        self._agent_corners_world_m = box_corners(pose[:, 0], pose[:, 1], pose[:, 2], box[:, 0], box[:, 1])
        self._pixel_from_ego = pixel_from_ego(config)
        # The ego box is the same in every frame: drawn once with the transform of every other
        # layer (so it agrees with them to the sub-pixel).
        self._ego_corners_m = np.array(
            [[config.ego_rear_axle_to_front_m, config.ego_width_m / 2],
             [-config.ego_rear_axle_to_rear_m, config.ego_width_m / 2],
             [-config.ego_rear_axle_to_rear_m, -config.ego_width_m / 2],
             [config.ego_rear_axle_to_front_m, -config.ego_width_m / 2]]
        )
        self._ego_image = np.zeros((size, size), np.uint8)
        cv2.fillPoly(self._ego_image, [_fixed_round(_apply(self._pixel_from_ego, self._ego_corners_m))], 1,
                     cv2.LINE_8, TIWM6_SHIFT_BITS)
        # Pixel-space cull window: OpenCV can set pixels up to half a pixel outside a polygon, so a
        # ring is kept if its bbox reaches within one pixel of the image.
        self._cull_px = (-1.0, size + 0.0)
        # World-space cull radius: the centre-to-corner distance of the image (size/sqrt 2) plus
        # 2 px for OpenCV's half-pixel reach; any ring that can touch the rotated image passes.
        half_diag_px = size / np.sqrt(2.0) + 2.0
        self._view_radius_m = half_diag_px * config.resolution_m_per_px

    def _draw_tiwm6(self, k: int, out: np.ndarray, view: int) -> None:
        """Draw frame k in the ego frame of frame `view` into `out`, a zeroed uint8 (6, H, W) array."""
        scale = float(1 << TIWM6_SHIFT_BITS)
        pixel_from_world = self._pixel_from_ego @ ego_from_world(self._ego_x[view], self._ego_y[view],
                                                                 self._ego_heading[view])
        fixed_from_world = pixel_from_world[:2] * scale  # (2, 3) straight to fixed-point units
        if view == k:
            out[0] = self._ego_image
        else:  # the ego box at frame k's pose, in the view frame
            corners_world_m = _apply(world_from_body(self._ego_x[k], self._ego_y[k], self._ego_heading[k]),
                                     self._ego_corners_m)
            points = np.rint(corners_world_m @ fixed_from_world[:, :2].T + fixed_from_world[:, 2]).astype(np.int32)
            cv2.fillPoly(out[0], [points], 1, cv2.LINE_8, TIWM6_SHIFT_BITS)

        # Map: cull by world bbox against a square around the rear axle that contains the rotated
        # image, transform only the surviving rings, fill each ring on its own (one fillPoly call
        # with overlapping rings would XOR their overlap).
        polygons = self._map
        if len(polygons):
            r = self._view_radius_m
            x, y = self._ego_x[view], self._ego_y[view]
            for index in polygons.in_bbox(np.array([x - r, y - r, x + r, y + r])):
                ring = polygons.vertices_world_m[polygons.starts[index]:polygons.starts[index + 1]]
                points = np.rint(ring @ fixed_from_world[:, :2].T + fixed_from_world[:, 2]).astype(np.int32)
                cv2.fillPoly(out[polygons.group[index]], [points], 1, cv2.LINE_8, TIWM6_SHIFT_BITS)

        # Agents: every box of the frame, whatever its category; boxes partly outside are clipped
        # by OpenCV, boxes wholly outside are skipped.
        row0, row1 = self._row0[k], self._row0[k + 1]
        if row1 > row0:
            corners = self._agent_corners_world_m[row0:row1]
            fixed = np.rint(corners @ fixed_from_world[:, :2].T + fixed_from_world[:, 2]).astype(np.int32)
            lo_px, hi_px = self._cull_px
            lo, hi = fixed.min(axis=1) / scale, fixed.max(axis=1) / scale
            visible = np.flatnonzero(np.all((hi >= lo_px) & (lo <= hi_px), axis=1))
            agents = out[1]
            for i in visible:
                cv2.fillPoly(agents, [fixed[i]], 1, cv2.LINE_8, TIWM6_SHIFT_BITS)

    # -- nuplan4 ---------------------------------------------------------------------------------

    def _prepare_nuplan4(self, features: Sequence[MapFeature], size: int) -> None:
        config = self.config
        layers = [layer for layer, _ in config.roadmap_values]  # type: ignore[union-attr]
        pass_of_layer = {layer: i for i, layer in enumerate(layers)}
        chosen = [f for f in features if f.layer in pass_of_layer]
        self._roadmap = _Polygons(
            [np.asarray(f.coords_world_m, np.float64) for f in chosen],
            [pass_of_layer[f.layer] for f in chosen],
            with_geometry=True,
        )
        values = [value for _, value in config.roadmap_values]  # type: ignore[union-attr]
        self._roadmap_value = np.array(values, np.float64)

        # Baseline paths are selected through their lane, as nuPlan's get_baseline_paths_raster
        # queries the map: a lane's baseline when the LANE polygon meets the query box, a connector's
        # when its `lane_connectors` line (its centreline: the baseline itself) does; lanes are drawn
        # before connectors. A baseline whose lane is not in the scenario is queried on its own line.
        owners = {(f.layer, f.feature_id) for f in features if f.layer in _BASELINE_LANE_LAYERS}
        lane_polygons = {f.feature_id: f.coords_world_m for f in features if f.layer == "LANE"}
        baselines = [f for f in features if f.layer == "BASELINE_PATH"]

        def draw_rank(feature: MapFeature) -> int:
            owner = feature.baseline_owner()
            return _BASELINE_LANE_LAYERS.index(owner[0]) if owner in owners else len(_BASELINE_LANE_LAYERS)

        baselines.sort(key=draw_rank)  # stable: keeps the feature order inside a layer
        query = [
            shapely.Polygon(lane_polygons[b.lane_id]) if b.lane_id in lane_polygons
            else shapely.LineString(b.coords_world_m)
            for b in baselines
        ]
        self._baseline_lines = [_homogeneous(np.asarray(b.coords_world_m, np.float64)) for b in baselines]
        self._baseline_tree = shapely.STRtree(query) if query else None

        res = config.resolution_m_per_px
        # nuPlan's ego layer: a fixed axis-aligned rectangle in pixels (no transform, no flip), its
        # sizes truncated to whole pixels: int(2.297/0.5)=4, int(4.049/0.5)=8, int(1.127/0.5)=2.
        width_px = int(config.ego_width_m / res)
        front_px = int(config.ego_rear_axle_to_front_m / res)
        rear_px = int(config.ego_rear_axle_to_rear_m / res)
        col, row = int(size * 0.5), int(size * 0.5)  # ego_longitudinal_offset 0, the only consistent value
        self._ego_image = np.zeros((size, size), np.float32)
        top_left, bottom_right = (col - width_px // 2, row - front_px), (col + width_px // 2, row + rear_px)
        cv2.rectangle(self._ego_image, top_left, bottom_right, 1, -1)  # filled, both corners included
        self._scratch = np.zeros((3, size, size), np.float32)  # agents, roadmap, baselines before the flip

    def _draw_nuplan4(self, k: int, out: np.ndarray) -> None:
        """Draw frame k into `out`, a zeroed float32 (H, W, 4) array, as nuPlan would."""
        config = self.config
        size = int(config.size_px)  # type: ignore[arg-type]
        radius_m, res = config.half_extent_m, config.resolution_m_per_px
        self._scratch.fill(0.0)
        agents, roadmap, baselines = self._scratch
        x, y, heading = self._ego_x[k], self._ego_y[k], self._ego_heading[k]

        # Map layers are referenced to the ego *box centre* (nuPlan's `ego_state.agent.center`),
        # 1.461 m ahead of the rear axle: quirk, nuplan-devkit issue #223.
        offset_m = config.ego_rear_axle_to_center_m
        center_x, center_y = x + offset_m * np.cos(heading), y + offset_m * np.sin(heading)
        map_from_world = _NUPLAN_MAP_ALIGN @ np.linalg.inv(world_from_body(center_x, center_y, heading))
        # The map query is an axis-aligned square in world coordinates around the box centre, not
        # the rotated raster square: rotated corners can miss map objects (nuPlan's
        # get_proximal_map_objects, `intersects` on the exact geometry).
        patch = shapely.box(center_x - radius_m, center_y - radius_m, center_x + radius_m, center_y + radius_m)

        polygons = self._roadmap
        if polygons.tree is not None:
            hits = np.sort(polygons.tree.query(patch, predicate="intersects"))
            # Layer by layer in config order; a later layer overwrites an earlier one (no max).
            for draw_pass in range(len(self._roadmap_value)):
                value = float(self._roadmap_value[draw_pass])
                for index in hits[polygons.group[hits] == draw_pass]:
                    ring = polygons.homogeneous_world[polygons.starts[index]:polygons.starts[index + 1]]
                    points = _nuplan_map_fixed(ring, map_from_world, radius_m, res, NUPLAN_MAP_SHIFT_BITS)
                    # LINE_AA as nuPlan passes it; OpenCV draws LINE_8 on a float32 image anyway.
                    # (1, N, 2): the one-polygon array form; the stub types `pts` as a sequence only
                    cv2.fillPoly(roadmap, points[None], value, cv2.LINE_AA,  # type: ignore[call-overload]
                                 NUPLAN_MAP_SHIFT_BITS)

        if self._baseline_tree is not None:
            hits = np.sort(self._baseline_tree.query(patch, predicate="intersects"))
            lines = [
                _nuplan_map_fixed(self._baseline_lines[i], map_from_world, radius_m, res, NUPLAN_BASELINE_SHIFT_BITS)
                for i in hits
            ]
            if lines:
                assert config.baseline_thickness_px is not None  # nuplan4 sets it (RasterConfig)
                # One call draws each path independently, the same as nuPlan's call per path.
                cv2.polylines(baselines, lines, False, 1.0, config.baseline_thickness_px, cv2.LINE_AA,
                              NUPLAN_BASELINE_SHIFT_BITS)

        # Agents are referenced to the rear axle (unlike the map), rotated by SE2(0, 0, pi/2).
        row0, row1 = self._row0[k], self._row0[k + 1]
        if row1 > row0:
            raster_from_world = world_from_body(0.0, 0.0, np.pi / 2) @ np.linalg.inv(world_from_body(x, y, heading))
            pose = self._agent_pose[row0:row1]
            cos_h, sin_h = np.cos(pose[:, 2]), np.sin(pose[:, 2])
            m = raster_from_world
            agent_x = m[0, 0] * pose[:, 0] + m[0, 1] * pose[:, 1] + m[0, 2]
            agent_y = m[1, 0] * pose[:, 0] + m[1, 1] * pose[:, 1] + m[1, 2]
            agent_heading = np.arctan2(m[1, 0] * cos_h + m[1, 1] * sin_h, m[0, 0] * cos_h + m[0, 1] * sin_h)
            # Dropped unless the *centre* lies strictly inside: partly visible boxes vanish whole.
            keep = np.flatnonzero(
                (-radius_m < agent_x) & (agent_x < radius_m) & (-radius_m < agent_y) & (agent_y < radius_m)
            )
            if keep.size:
                size_m = self._agent_size[row0:row1][keep]
                corners = box_corners(agent_x[keep], agent_y[keep], agent_heading[keep], size_m[:, 0], size_m[:, 1])
                # nuPlan's discretisation (x - xmin) / (xmax - xmin) * W, truncated to 1/512 px.
                span_m = 2.0 * radius_m
                cols = (corners[..., 0] + radius_m) / span_m * size
                rows = (corners[..., 1] + radius_m) / span_m * size
                fixed = (np.stack([cols, rows], axis=-1) * (1 << NUPLAN_AGENT_SHIFT_BITS)).astype(np.int32)
                for box in fixed:
                    cv2.fillPoly(agents, box[None], 1.0, cv2.LINE_AA, NUPLAN_AGENT_SHIFT_BITS)

        # The ego layer is not flipped; the other three are (np.flip(axis=0) in nuPlan), which puts
        # the rear axle of the agents layer one row above the ego rectangle's centre row.
        out[..., 0] = self._ego_image
        out[..., 1] = agents[::-1]
        out[..., 2] = roadmap[::-1]
        out[..., 3] = baselines[::-1]


def _fixed_round(points_px: np.ndarray) -> np.ndarray:
    """Continuous pixel coordinates (..., 2) to int32 fixed point with TIWM6_SHIFT_BITS, rounded."""
    fixed: np.ndarray = np.rint(points_px * (1 << TIWM6_SHIFT_BITS)).astype(np.int32)
    return fixed


def _homogeneous(points: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) [x, y, 1]."""
    return np.concatenate([points, np.ones((len(points), 1))], axis=1)


def _nuplan_map_fixed(
    homogeneous_world: np.ndarray, map_from_world: np.ndarray, radius_m: float, res: float, shift_bits: int
) -> np.ndarray:
    """nuPlan's map vertex pipeline for one ring or path, homogeneous world (n, 3) -> int32 (n, 2).

    ((map_from_world @ homogeneous.T).T + radius) / resolution, times 2**shift, truncated toward
    zero (`astype(int64)`, not rounding), before nuPlan's vertical flip.
    """
    raster_m = (map_from_world @ homogeneous_world.T).T[:, :2]
    fixed: np.ndarray = (((raster_m + radius_m) / res) * (1 << shift_bits)).astype(np.int64).astype(np.int32)
    return fixed


def rasterize_frame(scenario: Scenario, frame_index: int, config: RasterConfig | None = None) -> np.ndarray:
    """One frame of one scenario (convenience; prefer a `ScenarioRasterizer` for several frames)."""
    return ScenarioRasterizer(scenario, config).frame(frame_index)
