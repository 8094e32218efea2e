"""Constants shared by every source and table: rates, vehicle geometry, vocabularies.

Values that come from nuPlan are nuPlan's (docs/nuplan.md says what is read as the devkit reads it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal, TypeAlias, get_args

#: Microseconds per second: timestamps are integer microseconds (nuPlan's).
US_PER_S: Final[int] = 1_000_000
#: nuPlan logs lidar_pc rows at 20 Hz; every table here uses the same rate.
FRAME_INTERVAL_US: Final[int] = 50_000
FRAME_RATE_HZ: Final[int] = US_PER_S // FRAME_INTERVAL_US
#: Map features within this distance (m) of the ego's path go into a scenario (both sources).
MAP_MARGIN_M: Final[float] = 80.0


@dataclass(frozen=True)
class VehicleParameters:
    """Rigid box of a vehicle whose pose reference is its rear axle.

    Attributes:
        width_m: full width.
        rear_axle_to_front_m: rear axle to the front bumper.
        rear_axle_to_rear_m: rear axle to the rear bumper.
        wheelbase_m: rear axle to front axle.
    """

    width_m: float
    rear_axle_to_front_m: float
    rear_axle_to_rear_m: float
    wheelbase_m: float

    @property
    def length_m(self) -> float:
        return self.rear_axle_to_front_m + self.rear_axle_to_rear_m

    @property
    def rear_axle_to_center_m(self) -> float:
        """Distance from the rear axle forward to the box centre (1.461 m for the Pacifica)."""
        return self.length_m / 2.0 - self.rear_axle_to_rear_m


#: nuPlan's ego, `get_pacifica_parameters()`.
PACIFICA: Final[VehicleParameters] = VehicleParameters(
    width_m=2.297, rear_axle_to_front_m=4.049, rear_axle_to_rear_m=1.127, wheelbase_m=3.089
)

#: nuPlan's `category.name` values, in nuPlan's TrackedObjectType order.
AGENT_CATEGORIES: Final[tuple[str, ...]] = (
    "vehicle",
    "pedestrian",
    "bicycle",
    "traffic_cone",
    "barrier",
    "czone_sign",
    "generic_object",
)

#: Map layers stored in `map_features.layer` (nuPlan SemanticMapLayer names).
MAP_LAYERS: Final[tuple[str, ...]] = (
    "LANE",
    "LANE_CONNECTOR",
    "INTERSECTION",
    "STOP_LINE",
    "CROSSWALK",
    "BASELINE_PATH",
)
#: Layers whose geometry is a polygon; the others are polylines.
POLYGON_LAYERS: Final[frozenset[str]] = frozenset(
    {"LANE", "LANE_CONNECTOR", "INTERSECTION", "STOP_LINE", "CROSSWALK"}
)

#: nuPlan StopLineType names.
STOP_LINE_TYPES: Final[tuple[str, ...]] = (
    "PED_CROSSING",
    "STOP_SIGN",
    "TRAFFIC_LIGHT",
    "TURN_STOP",
    "YIELD",
    "UNKNOWN",
)
#: nuPlan lane-connector turn types.
TURN_TYPES: Final[tuple[str, ...]] = ("STRAIGHT", "LEFT", "RIGHT", "UTURN", "UNKNOWN")
#: nuPlan IntersectionType names used here.
INTERSECTION_TYPES: Final[tuple[str, ...]] = ("DEFAULT", "TRAFFIC_LIGHT", "STOP_SIGN")
#: nuPlan `traffic_light_status.status` text values.
TRAFFIC_LIGHT_STATUSES: Final[tuple[str, ...]] = ("green", "yellow", "red", "unknown")

#: The split a scenario belongs to (`scenarios.split`).
Split: TypeAlias = Literal["train", "val"]
SPLITS: Final[tuple[Split, ...]] = get_args(Split)
#: The source that made a scenario (`scenarios.source`) and the `--source` of a build.
SourceName: TypeAlias = Literal["synthetic", "nuplan"]
SOURCES: Final[tuple[SourceName, ...]] = get_args(SourceName)

#: Raster layouts: the paper's 6 channels and nuPlan's 4 (the dataset names its raster-cache folders by them).
Layout: TypeAlias = Literal["tiwm6", "nuplan4"]
LAYOUTS: Final[tuple[Layout, ...]] = get_args(Layout)
