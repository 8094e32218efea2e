"""Pixel tests of the rasterizer, with expectations computed by hand in the comments.

Conventions used below (docs/raster.md):
- tiwm6 at 256 px, 0.5 m/px: the rear axle is at continuous pixel (col, row) = (127.5, 127.5), so
  a point at ego (x forward, y left) lands at col = 127.5 - 2 y, row = 127.5 - 2 x.
- OpenCV fills, on each row, from the left edge rounded to the nearest integer to the right edge
  rounded likewise, both included; vertically the same. So an axis-aligned box spanning continuous
  cols [a, b] sets cols round(a)..round(b). Test boxes avoid .5 ties.
- nuplan4 at 224 px: the nuPlan conventions of docs/raster.md.

The bottom of the file holds an independent, loop-by-loop re-implementation of nuPlan's four raster
functions (get_ego_raster, get_agents_raster, get_roadmap_raster, get_baseline_paths_raster) written
from the documented conventions (nuplan-devkit cannot be installed here); nuplan4 must match it
pixel for pixel on hand-made and synthetic scenes.
"""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest
import shapely
from scipy.spatial.transform import Rotation

from tiwm_data.core.constants import FRAME_INTERVAL_US, PACIFICA
from tiwm_data.core.errors import ConfigError
from tiwm_data.core.geometry import ego_from_world
from tiwm_data.dataset.scenario import AgentTracks, EgoTrack, MapFeature, Scenario, ScenarioMeta
from tiwm_data.raster.config import NUPLAN4_CHANNELS, TIWM6_CHANNELS, RasterConfig
from tiwm_data.raster.rasterize import ScenarioRasterizer, pixel_from_ego, rasterize_frame

TIWM6 = RasterConfig()
NUPLAN4 = RasterConfig(layout="nuplan4")
EGO, AGENTS, LANE, INTERSECTION, STOP_LINE, CROSSWALK = range(6)
ROADMAP, BASELINES = 2, 3


# -- tiny hand-made scenes -------------------------------------------------------------------------


def make_scene(
    ego_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    boxes: list[tuple[float, float, float, float, float]] | None = None,
    features: list[MapFeature] | None = None,
    categories: list[str] | None = None,
) -> Scenario:
    """A one-frame scenario. `boxes` are (x_world_m, y_world_m, heading_rad, length_m, width_m)."""
    boxes = boxes or []
    n = len(boxes)
    one = np.ones(1)
    ego = EgoTrack(
        timestamp_us=np.array([1_000_000], np.int64),
        x_world_m=one * ego_pose[0], y_world_m=one * ego_pose[1], heading_world_rad=one * ego_pose[2],
        vx_body_mps=0 * one, vy_body_mps=0 * one, ax_body_mps2=0 * one, ay_body_mps2=0 * one,
        yaw_rate_radps=0 * one,
    )
    columns = np.array(boxes, dtype=np.float64).reshape(n, 5)
    agents = AgentTracks(
        frame_index=np.zeros(n, np.int32),
        track_token=np.array([f"t{i:03d}" for i in range(n)], dtype=object),
        category=np.array(categories or ["vehicle"] * n, dtype=object),
        x_world_m=columns[:, 0].copy(), y_world_m=columns[:, 1].copy(), heading_world_rad=columns[:, 2].copy(),
        length_m=columns[:, 3].copy(), width_m=columns[:, 4].copy(),
        vx_world_mps=np.zeros(n), vy_world_mps=np.zeros(n),
    )
    meta = ScenarioMeta(
        scenario_id="hand-made", source="synthetic", log_name="log", location="synthetic", map_name="m",
        map_version="0", start_timestamp_us=1_000_000, end_timestamp_us=1_000_000, num_frames=1,
        frame_interval_us=FRAME_INTERVAL_US, scenario_type="unknown", tags=(), split="train",
    )
    scenario = Scenario(meta, ego, agents, tuple(features or ()))
    scenario.validate()
    return scenario


def rect(feature_id: str, layer: str, x0: float, y0: float, x1: float, y1: float, **links: object) -> MapFeature:
    """An axis-aligned rectangle polygon feature (counter-clockwise, first vertex not repeated)."""
    ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
    return MapFeature(feature_id, layer, ring, **links)  # type: ignore[arg-type]


def line(feature_id: str, lane_id: str, points: list[tuple[float, float]], connector: bool = False) -> MapFeature:
    """A baseline path of LANE `lane_id` (of LANE_CONNECTOR `lane_id` if `connector`)."""
    link = {"lane_connector_id" if connector else "lane_id": lane_id}
    return MapFeature(feature_id, "BASELINE_PATH", np.array(points, dtype=np.float64), **link)  # type: ignore[arg-type]


def set_pixels(layer: np.ndarray) -> tuple[int, int, int, int, int]:
    """(row_min, row_max, col_min, col_max, count) of the nonzero pixels of a 2-D layer."""
    rows, cols = np.nonzero(layer)
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max()), len(rows)


def rotate_scene(scene_args: dict, angle_rad: float, pivot: tuple[float, float]) -> dict:
    """The same scene with the whole world rotated by angle_rad about `pivot` (ego heading too)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)

    def rot(x: float, y: float) -> tuple[float, float]:
        dx, dy = x - pivot[0], y - pivot[1]
        return pivot[0] + c * dx - s * dy, pivot[1] + s * dx + c * dy

    def wrap(h: float) -> float:
        return float(np.pi - np.mod(np.pi - h, 2 * np.pi))

    ex, ey, eh = scene_args["ego_pose"]
    boxes = [(*rot(x, y), wrap(h + angle_rad), length, width) for x, y, h, length, width in scene_args["boxes"]]
    features = [
        MapFeature(f.feature_id, f.layer, np.array([rot(x, y) for x, y in f.coords_world_m]), lane_id=f.lane_id,
                   lane_connector_id=f.lane_connector_id)
        for f in scene_args["features"]
    ]
    return {"ego_pose": (*rot(ex, ey), wrap(eh + angle_rad)), "boxes": boxes, "features": features}


def busy_scene_args() -> dict:
    """Ego at (100.3, 50.7) heading 0.3 rad with boxes and map features around it; generic
    (non-tie) coordinates so that rotated copies round identically."""
    features = [
        rect("l1", "LANE", 80.13, 45.21, 160.37, 48.77),
        rect("l2", "LANE", 80.13, 48.77, 160.37, 52.33),
        rect("lc", "LANE_CONNECTOR", 60.11, 46.0, 80.13, 52.0),
        rect("ix", "INTERSECTION", 60.11, 40.07, 80.13, 60.29),
        rect("sl", "STOP_LINE", 78.91, 45.21, 79.73, 52.33),
        rect("cw", "CROSSWALK", 81.03, 40.07, 84.19, 60.29),
        line("b1", "l1", [(80.13, 46.99), (120.0, 47.0), (160.37, 46.99)]),
        line("b2", "l2", [(80.13, 50.55), (160.37, 50.55)]),
        line("bc", "lc", [(60.11, 49.01), (80.13, 49.01)], connector=True),
    ]
    boxes = [(120.31, 47.03, 0.02, 4.61, 1.93), (90.77, 50.51, -0.05, 5.13, 2.11),
             (95.17, 57.93, 1.41, 0.71, 0.67), (140.9, 60.3, 2.9, 4.4, 1.8)]
    return {"ego_pose": (100.3, 50.7, 0.3), "boxes": boxes, "features": features}


# -- config ----------------------------------------------------------------------------------------


def test_layout_defaults() -> None:
    assert (TIWM6.size_px, TIWM6.resolution_m_per_px, TIWM6.channels) == (256, 0.5, TIWM6_CHANNELS)
    assert (TIWM6.shape, TIWM6.dtype) == ((6, 256, 256), np.uint8)
    assert TIWM6.lane_includes_connectors is False and TIWM6.roadmap_values is None
    assert (NUPLAN4.size_px, NUPLAN4.channels, NUPLAN4.shape, NUPLAN4.dtype) == (
        224, NUPLAN4_CHANNELS, (224, 224, 4), np.float32)
    assert NUPLAN4.roadmap_values == (("LANE", 1.0), ("INTERSECTION", 1.0), ("STOP_LINE", 0.5), ("CROSSWALK", 0.5))
    assert NUPLAN4.baseline_thickness_px == 1 and NUPLAN4.half_extent_m == 56.0
    assert NUPLAN4.ego_rear_axle_to_center_m == pytest.approx(1.461)
    assert RasterConfig.for_layout("nuplan4", size_px=224) == NUPLAN4


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"layout": "nuplan3"}, "layout"),
        ({"size_px": 0}, "size_px"),
        ({"size_px": -256}, "size_px"),
        ({"size_px": 255.5}, "size_px"),
        ({"size_px": True}, "size_px"),
        ({"size_px": 100_000}, "size_px"),
        ({"resolution_m_per_px": 0.0}, "resolution_m_per_px"),
        ({"resolution_m_per_px": -0.5}, "resolution_m_per_px"),
        ({"resolution_m_per_px": float("nan")}, "resolution_m_per_px"),
        ({"resolution_m_per_px": float("inf")}, "resolution_m_per_px"),
        ({"ego_width_m": 0.0}, "ego_width_m"),
        ({"roadmap_values": (("LANE", 1.0),)}, "roadmap_values"),  # tiwm6 has no roadmap channel
        ({"layout": "nuplan4", "roadmap_values": (("ROAD", 1.0),)}, "roadmap_values"),
        ({"layout": "nuplan4", "roadmap_values": (("LANE", 1.0), ("LANE", 0.5))}, "roadmap_values"),
        ({"layout": "nuplan4", "baseline_thickness_px": 0}, "baseline_thickness_px"),
        ({"layout": "nuplan4", "lane_includes_connectors": True}, "lane_includes_connectors"),
    ],
    ids=lambda v: str(v),
)
def test_config_rejects_bad_values(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"RasterConfig.{field}"):
        RasterConfig(**overrides)


def test_unknown_layout_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"known layouts are \('tiwm6', 'nuplan4'\)"):
        RasterConfig(layout="bev9")


def test_config_round_trip_and_hash() -> None:
    custom = RasterConfig(layout="nuplan4", roadmap_values={"CROSSWALK": 0.25, "LANE": 1.0}, size_px=200)
    for config in (TIWM6, NUPLAN4, custom, RasterConfig(lane_includes_connectors=True)):
        document = json.loads(json.dumps(config.to_dict()))
        assert RasterConfig.from_dict(document) == config
        canonical = json.dumps(config.to_dict(), sort_keys=True, separators=(",", ":"))
        assert config.config_hash() == hashlib.sha256(canonical.encode()).hexdigest()
    assert custom.roadmap_values == (("CROSSWALK", 0.25), ("LANE", 1.0))  # dict order = draw order
    hashes = {c.config_hash() for c in (TIWM6, NUPLAN4, custom, RasterConfig(resolution_m_per_px=0.25))}
    assert len(hashes) == 4
    assert RasterConfig(size_px=256).config_hash() == TIWM6.config_hash()  # defaults resolve first
    with pytest.raises(ConfigError, match="unknown fields"):
        RasterConfig.from_dict({**TIWM6.to_dict(), "colour": "red"})
    with pytest.raises(ConfigError, match="format_version"):
        RasterConfig.from_dict({**TIWM6.to_dict(), "format_version": 0})
    with pytest.raises(ConfigError, match="channels"):
        RasterConfig.from_dict({**TIWM6.to_dict(), "channels": list(NUPLAN4_CHANNELS)})


# -- transforms ------------------------------------------------------------------------------------


def test_transforms_closed_form() -> None:
    # Ego at (10, 20) heading +90 deg (north): a world point 5 m north is 5 m ahead; 3 m west is 3 m left.
    matrix = ego_from_world(10.0, 20.0, np.pi / 2)
    np.testing.assert_allclose(matrix @ [10.0, 25.0, 1.0], [5.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(matrix @ [7.0, 20.0, 1.0], [0.0, 3.0, 1.0], atol=1e-12)
    # tiwm6: ahead is up (row 127.5 - 2x), left is image-left (col 127.5 - 2y).
    np.testing.assert_allclose(pixel_from_ego(TIWM6) @ [5.0, 3.0, 1.0], [121.5, 117.5, 1.0])
    # nuplan4 agents frame: rear axle at col 112, row 111.
    np.testing.assert_allclose(pixel_from_ego(NUPLAN4) @ [0.0, 0.0, 1.0], [112.0, 111.0, 1.0])


# -- tiwm6 -----------------------------------------------------------------------------------------

# Ego footprint (Pacifica) in tiwm6: cols 127.5 -+ 2.297 = [125.203, 129.797] -> 125..130 (6 cols);
# rows 127.5 - 8.098 = 119.402 .. 127.5 + 2.254 = 129.754 -> 119..130 (12 rows): 72 px.
TIWM6_EGO = (119, 130, 125, 130, 72)


def test_tiwm6_empty_scene_has_only_the_ego() -> None:
    raster = rasterize_frame(make_scene(), 0)
    assert raster.shape == (6, 256, 256) and raster.dtype == np.uint8
    assert set_pixels(raster[EGO]) == TIWM6_EGO
    assert np.unique(raster[EGO]).tolist() == [0, 1]
    assert not raster[1:].any()


def test_tiwm6_ego_footprint_is_the_pacifica_box() -> None:
    raster = rasterize_frame(make_scene(), 0)[EGO]
    rows, cols = np.nonzero(raster)
    # A full rectangle: every pixel of the bounding box is set.
    assert len(rows) == (rows.max() - rows.min() + 1) * (cols.max() - cols.min() + 1)
    # The set region spans the metric box rounded outwards by at most one pixel.
    assert (rows.max() - rows.min() + 1) * 0.5 == pytest.approx(PACIFICA.length_m, abs=1.0)
    assert (cols.max() - cols.min() + 1) * 0.5 == pytest.approx(PACIFICA.width_m, abs=1.0)
    # More of the box lies ahead of the rear axle (row 127.5) than behind it: 9 rows vs 3.
    assert (rows < 127.5).sum() == 9 * 6 and (rows > 127.5).sum() == 3 * 6


def test_tiwm6_box_straight_ahead_lands_above_the_ego() -> None:
    # Centre 20 m ahead, 4.4 x 1.8 m: rows 127.5 - 40 -+ 4.4 = [83.1, 91.9] -> 83..92;
    # cols 127.5 -+ 1.8 = [125.7, 129.3] -> 126..129.
    raster = rasterize_frame(make_scene(boxes=[(20.0, 0.0, 0.0, 4.4, 1.8)]), 0)
    assert set_pixels(raster[AGENTS]) == (83, 92, 126, 129, 40)


def test_tiwm6_box_on_the_left_lands_on_image_left() -> None:
    # Centre 10 m to the left: cols 127.5 - 20 -+ 1.8 = [105.7, 109.3] -> 106..109; rows
    # 127.5 -+ 4.4 = [123.1, 131.9] -> 123..132.
    raster = rasterize_frame(make_scene(boxes=[(0.0, 10.0, 0.0, 4.4, 1.8)]), 0)
    assert set_pixels(raster[AGENTS]) == (123, 132, 106, 109, 40)


def test_tiwm6_follows_the_ego_heading() -> None:
    # Ego at (100, 50) heading north; a box 20 m north, also heading north, is straight ahead:
    # the same pixels as the heading-0 case above.
    scene = make_scene(ego_pose=(100.0, 50.0, np.pi / 2), boxes=[(100.0, 70.0, np.pi / 2, 4.4, 1.8)])
    assert set_pixels(rasterize_frame(scene, 0)[AGENTS]) == (83, 92, 126, 129, 40)
    # A box heading east 10 m east of a north-facing ego is on its right and lies across the image.
    scene = make_scene(ego_pose=(100.0, 50.0, np.pi / 2), boxes=[(110.0, 50.0, 0.0, 4.4, 1.8)])
    # cols 127.5 + 20 -+ 4.4 = [143.1, 151.9] -> 143..152; rows 127.5 -+ 1.8 -> 126..129.
    assert set_pixels(rasterize_frame(scene, 0)[AGENTS]) == (126, 129, 143, 152, 40)


@pytest.mark.parametrize("quarter_turns", [1, 2, -1])
def test_tiwm6_rotating_the_world_with_the_ego_changes_nothing(quarter_turns: int) -> None:
    args = busy_scene_args()
    expected = rasterize_frame(make_scene(**args), 0)
    assert expected[1:].any(axis=(1, 2)).all()  # every channel has content
    rotated = rotate_scene(args, quarter_turns * np.pi / 2, pivot=(3.0, -7.0))
    np.testing.assert_array_equal(rasterize_frame(make_scene(**rotated), 0), expected)


def test_tiwm6_arbitrary_rotation_matches_up_to_boundary_pixels() -> None:
    args = busy_scene_args()
    expected = rasterize_frame(make_scene(**args), 0).astype(bool)
    got = rasterize_frame(make_scene(**rotate_scene(args, 0.6435, pivot=(-40.0, 12.0))), 0).astype(bool)
    # Only ulp-level differences in the vertices: at most a handful of boundary pixels flip.
    assert (expected != got).sum() <= 0.002 * expected.sum()


def test_tiwm6_polygon_and_box_across_the_border_are_clipped_not_dropped() -> None:
    # LANE x in [50.2, 80] ahead, y in [-1.9, 2.1]: rows 127.5 - 2x -> [-32.5, 27.1] -> 0..27 visible;
    # cols 127.5 - 2y -> [123.3, 131.3] -> 123..131.
    # Box centred 65 m ahead (outside the image), 10.4 m long: rows [-12.9, 7.9] -> 0..8 visible.
    scene = make_scene(boxes=[(65.0, 0.0, 0.0, 10.4, 1.8)], features=[rect("l", "LANE", 50.2, -1.9, 80.0, 2.1)])
    raster = rasterize_frame(scene, 0)
    assert set_pixels(raster[LANE]) == (0, 27, 123, 131, 28 * 9)
    assert set_pixels(raster[AGENTS]) == (0, 8, 126, 129, 9 * 4)


def test_tiwm6_channels_and_categories() -> None:
    args = busy_scene_args()
    cats = ["vehicle", "vehicle", "pedestrian", "traffic_cone"]
    raster = rasterize_frame(make_scene(**args, categories=cats), 0)
    assert np.unique(raster).tolist() == [0, 1]
    # Each map feature lands in its own channel, with the one reference point.
    def only(feature_id: str) -> np.ndarray:
        keep = [f for f in args["features"] if f.feature_id == feature_id]
        return rasterize_frame(make_scene(ego_pose=args["ego_pose"], features=keep), 0)

    np.testing.assert_array_equal(only("sl")[STOP_LINE], raster[STOP_LINE])
    np.testing.assert_array_equal(only("cw")[CROSSWALK], raster[CROSSWALK])
    np.testing.assert_array_equal(only("ix")[INTERSECTION], raster[INTERSECTION])
    # Lane connectors are left out of LANE (as nuPlan) unless asked for.
    assert not only("lc").any(axis=(1, 2))[1:].any()
    with_connectors = ScenarioRasterizer(make_scene(**args), RasterConfig(lane_includes_connectors=True)).frame(0)
    assert with_connectors[LANE].sum() > raster[LANE].sum()
    # All four boxes are drawn whatever their category (the fourth is a traffic cone).
    boxes_only = [rasterize_frame(make_scene(ego_pose=args["ego_pose"], boxes=[b], categories=[c]), 0)[AGENTS]
                  for b, c in zip(args["boxes"], cats, strict=True)]
    assert all(b.any() for b in boxes_only)
    np.testing.assert_array_equal(np.maximum.reduce(boxes_only), raster[AGENTS])


def test_frames_stacks_frame_and_checks_indices() -> None:
    scene = make_scene(**busy_scene_args())
    for config in (TIWM6, NUPLAN4):
        rasterizer = ScenarioRasterizer(scene, config)
        stack = rasterizer.frames([0, 0])
        assert stack.shape == (2, *config.shape) and stack.dtype == config.dtype
        np.testing.assert_array_equal(stack[1], rasterizer.frame(0))
        with pytest.raises(IndexError, match="frame index 1"):
            rasterizer.frame(1)


# -- nuplan4 ---------------------------------------------------------------------------------------


def test_nuplan4_ego_rectangle_is_fixed_pixels() -> None:
    # int(2.297/0.5)=4, int(4.049/0.5)=8, int(1.127/0.5)=2 around (col 112, row 112):
    # cv2.rectangle((110, 104), (114, 114)) inclusive -> cols 110..114 x rows 104..114 = 55 px,
    # whatever the ego heading.
    for heading in (0.0, 0.7, -2.0):
        raster = rasterize_frame(make_scene(ego_pose=(5.0, 6.0, heading)), 0, NUPLAN4)
        assert raster.shape == (224, 224, 4) and raster.dtype == np.float32
        assert set_pixels(raster[..., EGO]) == (104, 114, 110, 114, 55)
        assert not raster[..., 1:].any()


def test_nuplan4_agents_sit_one_row_above_the_ego_and_the_map_three_rows_below() -> None:
    # The same 4.4 x 1.8 m rectangle centred on the rear axle, once as an agent and once as a
    # stop line. Cols: 112 -+ 1.8 = [110.2, 113.8] -> 110..114 in both.
    # Agent: pre-flip rows 112 -+ 4.4 = [107.6, 116.4] -> 108..116, flipped 223 - r -> 107..115,
    # centre row 111 (the ego rectangle's rear-axle row is 112: a 1 px offset).
    # Stop line (box-centre reference, 1.461 m = 2.922 px): pre-flip rows 112 - 2.922 -+ 4.4 =
    # [104.678, 113.478] -> 105..113, flipped 110..118, centre row 114: 2.92 px below the agent.
    scene = make_scene(boxes=[(0.0, 0.0, 0.0, 4.4, 1.8)], features=[rect("s", "STOP_LINE", -2.2, -0.9, 2.2, 0.9)])
    raster = rasterize_frame(scene, 0, NUPLAN4)
    assert set_pixels(raster[..., AGENTS]) == (107, 115, 110, 114, 45)
    assert set_pixels(raster[..., ROADMAP]) == (110, 118, 110, 114, 45)
    assert np.unique(raster[..., ROADMAP]).tolist() == [0.0, 0.5]
    # tiwm6 puts both at the same place: rows 127.5 -+ 4.4 -> 123..132.
    tiwm6 = rasterize_frame(scene, 0)
    np.testing.assert_array_equal(tiwm6[AGENTS], tiwm6[STOP_LINE])


def test_nuplan4_drops_agents_whose_centre_is_outside() -> None:
    # Centre 65 m ahead (> 56 m), 30 m long: it would reach 15 m into the image, but nuPlan drops it.
    boxes = [(65.0, 0.0, 0.0, 30.0, 1.8), (0.0, -57.0, 0.0, 4.4, 8.0), (20.0, 0.0, 0.0, 4.4, 1.8)]
    raster = rasterize_frame(make_scene(boxes=boxes), 0, NUPLAN4)
    # Only the third box: pre-flip rows 152 -+ 4.4 -> 148..156, flipped 67..75.
    assert set_pixels(raster[..., AGENTS]) == (67, 75, 110, 114, 45)
    assert rasterize_frame(make_scene(boxes=boxes[:2]), 0)[AGENTS].any()  # tiwm6 clips them instead


def test_nuplan4_roadmap_overwrites_in_layer_order_and_baselines() -> None:
    features = [
        rect("lane", "LANE", -10.3, -1.7, 30.3, 1.7),
        rect("sl", "STOP_LINE", 10.2, -1.7, 11.1, 1.7),
        rect("cw", "CROSSWALK", 20.2, -5.3, 23.1, 5.3),
        line("bp", "lane", [(-10.3, 0.3), (30.3, 0.3)]),
    ]
    raster = rasterize_frame(make_scene(features=features), 0, NUPLAN4)
    roadmap = raster[..., ROADMAP]
    assert np.unique(roadmap).tolist() == [0.0, 0.5, 1.0]
    # Centre column 112 going up the image: lane 1.0, the stop line 0.5 on top of it, lane again,
    # then the crosswalk 0.5. Stop line x in [10.2, 11.1]: pre-flip rows 112 + 2(x - 1.461) ->
    # [129.478, 131.278] -> 129..131, flipped 92..94.
    assert np.flatnonzero(roadmap[:, 112] == 0.5)[-3:].tolist() == [92, 93, 94]
    assert roadmap[91, 112] == 1.0 and roadmap[95, 112] == 1.0
    # Baseline y = 0.3: col 112 - 0.6 = 111.4 -> 111, one pixel wide; x in [-10.3, 30.3] ->
    # pre-flip rows 112 + 2(x - 1.461) = [88.478, 169.678], end points rounded -> 88..170,
    # flipped 53..135.
    baseline = raster[..., BASELINES]
    assert np.unique(baseline).tolist() == [0.0, 1.0]
    rows, cols = np.nonzero(baseline)
    assert set(cols.tolist()) == {111} and (rows.min(), rows.max()) == (53, 135)


def test_nuplan4_axis_aligned_map_query_misses_rotated_corners() -> None:
    # Ego at the origin heading 45 deg. A crosswalk around world (0, 70) is 49.5 m ahead and 49.5 m
    # left: inside the rotated image (|x - 1.461|, |y| < 56), but outside nuPlan's axis-aligned query
    # square (box centre (1.033, 1.033) +- 56 m reaches y = 57.03).
    features = [rect("cw", "CROSSWALK", -1.0, 69.0, 1.0, 71.0)]
    scene = make_scene(ego_pose=(0.0, 0.0, np.pi / 4), features=features)
    assert not rasterize_frame(scene, 0, NUPLAN4)[..., ROADMAP].any()
    assert rasterize_frame(scene, 0)[CROSSWALK].any()


def test_nuplan4_queries_a_connector_by_its_centreline() -> None:
    # Heading 45 deg again: the query square ends at world y = 57.03 but the image reaches further.
    # A polygon over y in [56, 61] meets the square; its centreline at y = 60 does not, yet lies in
    # the image (42.4 m ahead, 42.4 m left). nuPlan queries lanes by their polygon and connectors by
    # their `lane_connectors` line.
    def baselines(layer: str) -> np.ndarray:
        features = [rect("a", layer, -5.0, 56.0, 5.0, 61.0),
                    line("b", "a", [(-5.0, 60.0), (5.0, 60.0)], connector=layer == "LANE_CONNECTOR")]
        scene = make_scene(ego_pose=(0.0, 0.0, np.pi / 4), features=features)
        return rasterize_frame(scene, 0, NUPLAN4)[..., BASELINES]

    assert baselines("LANE").any()
    assert not baselines("LANE_CONNECTOR").any()
    # Moved to y = 56 (inside the query square) it is drawn.
    inside = make_scene(ego_pose=(0.0, 0.0, np.pi / 4), features=[rect("cw", "CROSSWALK", -1.0, 55.0, 1.0, 57.0)])
    assert rasterize_frame(inside, 0, NUPLAN4)[..., ROADMAP].any()


def test_nuplan4_matches_reference_on_hand_made_scenes() -> None:
    args = busy_scene_args()
    scenes = [make_scene(**args)]
    scenes += [make_scene(**rotate_scene(args, angle, pivot=(0.0, 0.0))) for angle in (0.4, 2.2, -1.1)]
    for scene in scenes:
        np.testing.assert_array_equal(rasterize_frame(scene, 0, NUPLAN4), reference_nuplan_raster(scene, 0))


# -- real synthetic scenario -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_scenario() -> Scenario:
    from tiwm_data.synthetic.config import SyntheticConfig
    from tiwm_data.synthetic.log import generate_log

    return generate_log(SyntheticConfig(num_scenarios=8), 0)[0]


def test_smoke_on_a_synthetic_scenario(synthetic_scenario: Scenario) -> None:
    frames = [0, 57, 120, synthetic_scenario.meta.num_frames - 1]
    tiwm6 = ScenarioRasterizer(synthetic_scenario).frames(frames)
    assert tiwm6.shape == (4, 6, 256, 256) and np.unique(tiwm6).tolist() == [0, 1]
    assert (tiwm6[:, EGO] == tiwm6[0, EGO]).all()
    assert tiwm6[:, LANE].any(axis=(1, 2)).all() and tiwm6[:, AGENTS].any()
    nuplan4 = ScenarioRasterizer(synthetic_scenario, NUPLAN4).frames(frames)
    assert nuplan4.shape == (4, 224, 224, 4) and nuplan4.dtype == np.float32
    assert set(np.unique(nuplan4[..., ROADMAP]).tolist()) <= {0.0, 0.5, 1.0}
    for slot, k in enumerate(frames):
        np.testing.assert_array_equal(nuplan4[slot], reference_nuplan_raster(synthetic_scenario, k))


# -- independent re-implementation of nuPlan's raster functions ------------------------------------
# Written loop by loop from nuPlan's conventions in docs/raster.md (not from the rasterizer above):
# nuPlan-style SE2 matrices inverted with np.linalg.inv, scipy's rotation for the map, a brute-force
# shapely `intersects` over every map object, one OpenCV call per object.


def _se2(x: float, y: float, h: float) -> np.ndarray:
    return np.array([[np.cos(h), -np.sin(h), x], [np.sin(h), np.cos(h), y], [0.0, 0.0, 1.0]])


def ref_get_ego_raster(shape: tuple[int, int], width_px: int, front_px: int, rear_px: int) -> np.ndarray:
    image = np.zeros(shape, np.float32)
    cx, cy = int(shape[1] * 0.5), int(shape[0] * 0.5)
    cv2.rectangle(image, (cx - width_px // 2, cy - front_px), (cx + width_px // 2, cy + rear_px), 1, -1)
    return image


def ref_get_agents_raster(rear_axle: tuple[float, float, float], boxes: list, x_range: tuple[float, float],
                          y_range: tuple[float, float], shape: tuple[int, int]) -> np.ndarray:
    image = np.zeros(shape, np.float32)
    width, height = shape
    transform = _se2(0.0, 0.0, np.pi / 2) @ np.linalg.inv(_se2(*rear_axle))
    for x, y, h, length, box_width in boxes:
        m = transform @ _se2(x, y, h)
        px, py, ph = m[0, 2], m[1, 2], np.arctan2(m[1, 0], m[0, 0])
        if not (x_range[0] < px < x_range[1] and y_range[0] < py < y_range[1]):
            continue
        corners = []
        for along, across in ((1, 1), (-1, 1), (-1, -1), (1, -1)):  # FL, RL, RR, FR
            dx, dy = along * length / 2, across * box_width / 2
            corners.append((px + np.cos(ph) * dx - np.sin(ph) * dy, py + np.sin(ph) * dx + np.cos(ph) * dy))
        corners = np.array(corners)
        cols = (corners[:, 0] - x_range[0]) / (x_range[1] - x_range[0]) * width
        rows = (corners[:, 1] - y_range[0]) / (y_range[1] - y_range[0]) * height
        pts = (np.stack([cols, rows], axis=1)[None] * 2**9).astype(np.int32)
        cv2.fillPoly(image, pts, color=1.0, shift=9, lineType=cv2.LINE_AA)
    return np.ascontiguousarray(np.flip(image, axis=0), dtype=np.float32)


def _ref_map_coords(center: tuple[float, float, float], coords: np.ndarray) -> np.ndarray:
    align = Rotation.from_euler("z", 90, degrees=True).as_matrix().astype(np.float32)
    transform = align @ np.linalg.inv(_se2(*center))
    homogeneous = np.hstack([coords, np.ones((len(coords), 1))])
    return (transform @ homogeneous.T).T[:, :2]


def ref_get_roadmap_raster(center: tuple[float, float, float], features: list[MapFeature],
                           map_features: dict[str, float], radius: float, shape: tuple[int, int],
                           resolution: float) -> np.ndarray:
    image = np.zeros(shape, np.float32)
    patch = shapely.box(center[0] - radius, center[1] - radius, center[0] + radius, center[1] + radius)
    for layer, color in map_features.items():
        for f in features:
            if f.layer != layer:
                continue
            polygon = shapely.Polygon(f.coords_world_m)
            if not polygon.intersects(patch):
                continue
            ring = np.array(polygon.exterior.coords)  # closed ring, as nuPlan reads it
            index = (radius + _ref_map_coords(center, ring)) / resolution
            pts = (index * 2**12).astype(np.int64)
            cv2.fillPoly(image, pts[None], color=color, shift=12, lineType=cv2.LINE_AA)
    return np.ascontiguousarray(np.flip(image, axis=0), dtype=np.float32)


def ref_get_baseline_paths_raster(center: tuple[float, float, float], features: list[MapFeature], radius: float,
                                  shape: tuple[int, int], resolution: float, thickness: int) -> np.ndarray:
    image = np.zeros(shape, np.float32)
    patch = shapely.box(center[0] - radius, center[1] - radius, center[0] + radius, center[1] + radius)
    paths = [f for f in features if f.layer == "BASELINE_PATH"]
    for layer in ("LANE", "LANE_CONNECTOR"):
        for lane in features:
            if lane.layer != layer:
                continue
            mine = [p for p in paths if p.baseline_owner() == (layer, lane.feature_id)]
            # the devkit's proximity geometry: lanes_polygons for a lane, the lane_connectors line (the
            # connector's baseline in our maps) for a connector
            geometry = (shapely.Polygon(lane.coords_world_m) if layer == "LANE"
                        else shapely.MultiLineString([p.coords_world_m for p in mine]))
            if not geometry.intersects(patch):
                continue
            for path in mine:
                index = (radius + _ref_map_coords(center, path.coords_world_m)) / resolution
                pts = (index * 2**13).astype(np.int64)
                cv2.polylines(image, [pts], isClosed=False, color=1, thickness=thickness, shift=13,
                              lineType=cv2.LINE_AA)
    return np.ascontiguousarray(np.flip(image, axis=0), dtype=np.float32)


def reference_nuplan_raster(scenario: Scenario, k: int, config: RasterConfig = NUPLAN4) -> np.ndarray:
    """nuPlan's RasterFeatureBuilder output for frame k, (H, W, 4) float32."""
    size, res = config.size_px, config.resolution_m_per_px
    shape = (size, size)
    radius = size * res / 2
    x, y, h = (float(v[k]) for v in (scenario.ego.x_world_m, scenario.ego.y_world_m, scenario.ego.heading_world_rad))
    d = (config.ego_rear_axle_to_front_m + config.ego_rear_axle_to_rear_m) / 2 - config.ego_rear_axle_to_rear_m
    center = (x + d * np.cos(h), y + d * np.sin(h), h)
    a = scenario.agents
    rows = np.flatnonzero(a.frame_index == k)
    boxes = [(a.x_world_m[i], a.y_world_m[i], a.heading_world_rad[i], a.length_m[i], a.width_m[i]) for i in rows]
    features = list(scenario.map_features)
    layers = [
        ref_get_ego_raster(shape, int(config.ego_width_m / res), int(config.ego_rear_axle_to_front_m / res),
                           int(config.ego_rear_axle_to_rear_m / res)),
        ref_get_agents_raster((x, y, h), boxes, (-radius, radius), (-radius, radius), shape),
        ref_get_roadmap_raster(center, features, dict(config.roadmap_values), radius, shape, res),
        ref_get_baseline_paths_raster(center, features, radius, shape, res, config.baseline_thickness_px),
    ]
    return np.dstack(layers).astype(np.float32)


# -- history frames in the anchor's ego frame -------------------------------------------------------


def straight_scene(num_frames: int = 41, speed_mps: float = 10.0) -> Scenario:
    """The ego at `speed_mps` along +x (heading 0) past a static lane rectangle, with a parked box
    beside it and a box driving ahead of it at half its speed."""
    t_s = np.arange(num_frames) * FRAME_INTERVAL_US / 1e6
    x = speed_mps * t_s
    zeros = np.zeros(num_frames)
    ego = EgoTrack(
        timestamp_us=1_000_000 + np.arange(num_frames, dtype=np.int64) * FRAME_INTERVAL_US,
        x_world_m=x, y_world_m=zeros.copy(), heading_world_rad=zeros.copy(), vx_body_mps=zeros + speed_mps,
        vy_body_mps=zeros.copy(), ax_body_mps2=zeros.copy(), ay_body_mps2=zeros.copy(), yaw_rate_radps=zeros.copy(),
    )
    frames = np.repeat(np.arange(num_frames, dtype=np.int32), 2)
    agents = AgentTracks(
        frame_index=frames, track_token=np.array(["a-parked", "b-ahead"] * num_frames, dtype=object),
        category=np.array(["vehicle", "vehicle"] * num_frames, dtype=object),
        x_world_m=np.stack([np.full(num_frames, 12.0), 20.0 + speed_mps / 2 * t_s], axis=1).reshape(-1),
        y_world_m=np.tile([4.0, 0.0], num_frames), heading_world_rad=np.zeros(2 * num_frames),
        length_m=np.full(2 * num_frames, 4.5), width_m=np.full(2 * num_frames, 1.8),
        vx_world_mps=np.tile([0.0, speed_mps / 2], num_frames), vy_world_mps=np.zeros(2 * num_frames),
    )
    meta = ScenarioMeta(
        scenario_id="straight", source="synthetic", log_name="log", location="synthetic", map_name="m",
        map_version="0", start_timestamp_us=1_000_000,
        end_timestamp_us=1_000_000 + (num_frames - 1) * FRAME_INTERVAL_US, num_frames=num_frames,
        frame_interval_us=FRAME_INTERVAL_US, scenario_type="unknown", tags=(), split="train",
    )
    scenario = Scenario(meta, ego, agents, (rect("lane", "LANE", -40.0, -2.0, 80.0, 2.0),
                                            rect("cross", "CROSSWALK", 30.0, -3.0, 33.0, 3.0)))
    scenario.validate()
    return scenario


def test_anchor_history_moves_the_ego_box_back_by_the_distance_driven() -> None:
    # at 10 m/s a history frame 0.5 s before t is 5 m behind: 10 px at 0.5 m/px, rows downwards
    rasterizer = ScenarioRasterizer(straight_scene(), RasterConfig(history_frame="anchor"))
    anchor, history = 30, np.array([0, 10, 20, 30])
    frames = rasterizer.frames(history, np.full(4, anchor))
    current = rasterizer.frame(anchor)
    for raster, k in zip(frames, history, strict=True):
        shift_px = round(10.0 * (anchor - k) * 0.05 / 0.5)
        np.testing.assert_array_equal(raster[EGO], np.roll(current[EGO], shift_px, axis=0), err_msg=f"frame {k}")
        np.testing.assert_array_equal(raster[LANE:], current[LANE:], err_msg=f"map, frame {k}")  # it stands still
    # agents keep their world motion: the parked box (y = 4 m: columns 117-121) stands still, the box
    # ahead (y = 0: columns 125-130) drives at 5 m/s, 2.5 m per 0.5 s: 5 px further up each frame
    parked = [set_pixels(raster[AGENTS][:, 112:124]) for raster in frames]
    assert parked[0][4] > 0 and all(p == parked[0] for p in parked)
    ahead = [set_pixels(raster[AGENTS][:, 124:134])[0] for raster in frames]
    assert np.diff(ahead).tolist() == [-5, -5, -5]


def test_own_history_is_the_frames_own_raster_and_nuplan4_has_no_anchor() -> None:
    scene = straight_scene()
    own = ScenarioRasterizer(scene, TIWM6)
    np.testing.assert_array_equal(own.frames([0, 10, 20, 30]), own.frames([0, 10, 20, 30], [0, 10, 20, 30]))
    with pytest.raises(ConfigError, match="history_frame: 'anchor' is a tiwm6 option"):
        RasterConfig(layout="nuplan4", history_frame="anchor")
    with pytest.raises(ValueError, match="nuplan4 draws every frame around its own ego pose"):
        ScenarioRasterizer(scene, NUPLAN4).frames([0], [30])
    with pytest.raises(ConfigError, match="history_frame: 'ahead' is not one of"):
        RasterConfig(history_frame="ahead")  # type: ignore[arg-type]
    assert RasterConfig().config_hash() == RasterConfig(history_frame="own").config_hash()
    assert "history_frame" not in RasterConfig().to_dict()
    assert RasterConfig.from_dict(RasterConfig(history_frame="anchor").to_dict()).history_frame == "anchor"
