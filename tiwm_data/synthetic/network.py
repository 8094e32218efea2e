"""The road network of a synthetic city as data, in nuPlan's map semantics: lanes and lane
connectors (`Segment`), roadblocks, junctions, crosswalks, stop lines and parked cars.
Right-hand traffic; lane index 0 is the leftmost lane of a roadblock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, TypeAlias

import numpy as np
from shapely.geometry import Polygon

from tiwm_data.synthetic.geometry import arc_lengths, curvature, tangent_headings

#: A segment is a LANE or a LANE_CONNECTOR.
SegmentKind: TypeAlias = Literal["lane", "connector"]
#: What a lane's end obeys: a signal, an all-way stop, a minor-road stop, the major road's right
#: of way, or nothing (the lane leaves the map).
LaneControl: TypeAlias = Literal["signal", "all_way_stop", "stop", "priority", "exit"]
#: How a junction is controlled.
JunctionControlKind: TypeAlias = Literal["signal", "all_way_stop", "two_way_stop"]
#: The turn of a connector (nuPlan's turn types); lanes have none, "UNKNOWN".
Turn: TypeAlias = Literal["STRAIGHT", "LEFT", "RIGHT"]
TurnType: TypeAlias = Literal[Turn, "UNKNOWN"]
#: The nuPlan stop-line types the city draws.
StopType: TypeAlias = Literal["TRAFFIC_LIGHT", "STOP_SIGN", "PED_CROSSING"]


@dataclass
class Segment:
    """A drivable centreline: a LANE or a LANE_CONNECTOR, with what the traffic model needs."""

    index: int
    feature_id: str
    kind: SegmentKind
    xy: np.ndarray  # (n, 2) world frame, driving direction
    width_m: float
    speed_limit_mps: float
    polygon: Polygon
    roadblock: int = -1  # lanes: Roadblock index
    lane_index: int = 0
    left: int = -1  # adjacent lane to the left in the same roadblock (-1: none)
    right: int = -1
    successors: list[int] = field(default_factory=list)
    junction: int = -1  # lane: junction at its end (-1: map exit); connector: its junction
    turn_type: TurnType = "UNKNOWN"
    from_lane: int = -1
    to_lane: int = -1
    control: LaneControl = "exit"  # lanes only
    stop_s_m: float = 0.0  # lane: where the front bumper waits when it may not enter the junction
    stop_line: int = -1  # index into Network.stop_lines
    crossings: list[tuple[int, float, float]] = field(default_factory=list)  # crosswalk, s range
    conflicts: set[int] = field(default_factory=set)  # connectors that cross or merge with this one
    is_entry: bool = False  # lane starts at the map edge
    left_boundary: np.ndarray | None = None
    right_boundary: np.ndarray | None = None
    s_m: np.ndarray = field(init=False)
    heading_rad: np.ndarray = field(init=False)
    curvature_1pm: np.ndarray = field(init=False)
    length_m: float = field(init=False)

    def __post_init__(self) -> None:
        self.s_m = arc_lengths(self.xy)
        self.heading_rad = np.unwrap(tangent_headings(self.xy))
        self.curvature_1pm = curvature(self.xy)
        self.length_m = float(self.s_m[-1])

    def boundaries(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right boundary polylines of a lane, (n, 2) each; connectors have none."""
        if self.left_boundary is None or self.right_boundary is None:
            raise ValueError(f"segment {self.feature_id} ({self.kind}) has no boundaries")
        return self.left_boundary, self.right_boundary


@dataclass
class Roadblock:
    """The lanes of one road in one direction."""

    index: int
    feature_id: str
    lanes: list[int]  # segment indices, left to right
    from_junction: int  # -1: map edge
    to_junction: int  # -1: map edge


@dataclass
class Junction:
    """A junction: its centre (2,), control, connectors (segment indices) and INTERSECTION box."""

    index: int
    feature_id: str
    xy: np.ndarray
    control: JunctionControlKind
    connectors: list[int] = field(default_factory=list)
    polygon: Polygon | None = None
    has_crosswalks: bool = False


@dataclass
class Crosswalk:
    """A CROSSWALK polygon with its walking axis from curb to curb."""

    index: int
    feature_id: str
    polygon: Polygon
    end_a: np.ndarray  # curb end points of the walking axis
    end_b: np.ndarray
    junction: int  # -1: mid-block
    approach: int = -1  # roadblock arriving at the junction across this crosswalk


@dataclass
class StopLine:
    """A STOP_LINE polygon across lane `lane` (a segment index)."""

    feature_id: str
    polygon: Polygon
    lane: int
    stop_type: StopType


@dataclass
class ParkedCar:
    """A parked car's box: centre, heading of its length axis and full size, city frame."""

    x_m: float
    y_m: float
    heading_rad: float
    length_m: float
    width_m: float


@dataclass
class Network:
    """One city's road network; every list is indexed by its features' `index`."""

    segments: list[Segment]
    roadblocks: list[Roadblock]
    junctions: list[Junction]
    crosswalks: list[Crosswalk]
    stop_lines: list[StopLine]
    parked_cars: list[ParkedCar]
    connector_groups: dict[tuple[int, int, int], str]  # (junction, in rb, out rb) -> feature id

    @property
    def lanes(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "lane"]

    @property
    def connectors(self) -> list[Segment]:
        return [s for s in self.segments if s.kind == "connector"]
