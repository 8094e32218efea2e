"""Load a `tiwm-data export-nuplan` directory with the unmodified nuplan-devkit and say what works.

    python scripts/tools/devkit_check.py EXPORT_DIR --devkit PATH/TO/nuplan-devkit [--logs 5] [--json out.json]

Run it in a virtual environment of its own that has the devkit's requirements (nuplan-devkit is not
on the package index: put a checkout of github.com/motional/nuplan-devkit on --devkit; docs/nuplan.md
lists the versions last checked). Nothing in tiwm imports this script or the devkit. Each check prints
PASS or FAIL with the exception; the exit status is 1 if any failed, 2 (one line) if --devkit holds
no nuplan package or it does not import. The maps are copied to a temporary directory first: the
devkit's map loader writes lock files into its map root.

Checks: GPKGMapsDB on the map index; NuPlanMap with every vector layer on every map a log uses; each
lane connector starts where its incoming lane ends and ends where its outgoing lane starts (the
devkit's lane graph); the first ego pose of every log lies in the drivable area; the scenario query
on every log; and for up to --logs logs a NuPlanScenario with the devkit's scenario mapping (15 s
from 3 s before the tag, 10 Hz): ego states, tracked objects, traffic lights, route ids resolving
on the map, mission goal, lidar-to-ego transform and past / future queries.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sqlite3
import sys
import tempfile
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

MAP_VERSION = "nuplan-maps-v1.0"
#: Lane-graph endpoints closer than this (m) count as joined.
JOIN_TOLERANCE_M = 0.5


class Checks:
    """PASS / FAIL lines and their record."""

    def __init__(self) -> None:
        self.results: list[dict[str, Any]] = []

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        try:
            value = fn()
        except Exception as exc:  # a check reports every failure, whatever its type
            where = traceback.extract_tb(exc.__traceback__)[-1]
            detail = f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})"
            self.results.append({"check": name, "ok": False, "detail": detail})
            print(f"FAIL {name}: {detail}")
            return None
        detail = value if isinstance(value, str) else ""  # a check's summary, not an object's repr
        self.results.append({"check": name, "ok": True, "detail": detail})
        print(f"PASS {name}" + (f": {detail}" if detail else ""))
        return value


def _query(db: Path, sql: str) -> list[tuple[Any, ...]]:
    connection = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return connection.execute(sql).fetchall()
    finally:
        connection.close()


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export", type=Path, help="an export-nuplan output directory")
    parser.add_argument("--devkit", type=Path, required=True, help="a nuplan-devkit checkout (the nuplan package)")
    parser.add_argument("--logs", type=int, default=5, help="logs to build a NuPlanScenario from (default 5)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    if not (args.devkit / "nuplan" / "__init__.py").is_file():
        parser.error(f"--devkit {args.devkit}: no nuplan package there (a nuplan-devkit checkout holds nuplan/)")
    return args


def import_devkit(checkout: Path) -> SimpleNamespace:
    """The devkit names the checks use, imported from the checkout (a one-line error and exit 2 if it does not
    import, e.g. without the devkit's requirements)."""
    sys.path.insert(0, str(checkout.resolve()))  # the checkout named by --devkit: it is not an installed package
    try:
        from nuplan.common.actor_state.state_representation import Point2D
        from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer
        from nuplan.common.maps.nuplan_map.map_factory import get_maps_api
        from nuplan.database.maps_db.gpkg_mapsdb import GPKGMapsDB
        from nuplan.database.nuplan_db.nuplan_scenario_queries import get_scenarios_from_db
        from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario import NuPlanScenario
        from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioExtractionInfo
    except ImportError as exc:
        print(f"devkit_check.py: error: the nuplan-devkit in {checkout} does not import ({type(exc).__name__}: {exc}); "
              "install its requirements", file=sys.stderr)
        raise SystemExit(2) from None
    return SimpleNamespace(Point2D=Point2D, get_pacifica_parameters=get_pacifica_parameters,
                           SemanticMapLayer=SemanticMapLayer, get_maps_api=get_maps_api, GPKGMapsDB=GPKGMapsDB,
                           get_scenarios_from_db=get_scenarios_from_db, NuPlanScenario=NuPlanScenario,
                           ScenarioExtractionInfo=ScenarioExtractionInfo)


def check_maps(checks: Checks, nuplan: SimpleNamespace, map_root: str, names: list[str]) -> dict[str, Any]:
    """The map index, then every map with every layer and its lane graph; the maps APIs that loaded, by name."""
    checks.run(f"GPKGMapsDB({MAP_VERSION})", lambda: (
        f"{len(nuplan.GPKGMapsDB(map_version=MAP_VERSION, map_root=map_root).get_locations())} locations"))
    apis = {}
    for name in names:
        api = checks.run(f"{name}: get_maps_api + initialize_all_layers",
                         lambda name=name: _initialised(nuplan.get_maps_api(map_root, MAP_VERSION, name)))
        if api is not None:
            apis[name] = api
            checks.run(f"{name}: lane graph direction", lambda api=api: _direction(api, nuplan.SemanticMapLayer))
    return apis


def check_logs(checks: Checks, nuplan: SimpleNamespace, map_root: str, map_of: dict[Path, str],
               apis: dict[str, Any], num_logs: int) -> None:
    """The first ego poses on the drivable area, the scenario query on every log, then a NuPlanScenario and its
    queries for up to `num_logs` logs with a tagged lidar_pc."""
    dbs = sorted(map_of)

    def drivable() -> str:
        inside = 0
        for db in dbs:
            x, y = _query(db, "SELECT ep.x, ep.y FROM lidar_pc lp JOIN ego_pose ep ON ep.token = lp.ego_pose_token "
                              "ORDER BY lp.timestamp LIMIT 1")[0]
            inside += bool(apis[map_of[db]].is_in_layer(nuplan.Point2D(x, y), nuplan.SemanticMapLayer.DRIVABLE_AREA))
        if inside != len(dbs):
            raise AssertionError(f"{len(dbs) - inside} of {len(dbs)} first ego poses outside DRIVABLE_AREA")
        return f"{inside} of {len(dbs)} first ego poses in DRIVABLE_AREA"

    if len(apis) == len(set(map_of.values())):
        checks.run("drivable area", drivable)
    tagged: dict[Path, Any] = {}

    def scenario_rows() -> str:
        count = 0
        for db in dbs:
            for row in nuplan.get_scenarios_from_db(str(db), None, None, None, True):
                count += 1
                if row["scenario_type"] not in (None, "unknown"):
                    tagged.setdefault(db, row)
        return f"{count} lidar_pcs offered by {len(dbs)} logs, {len(tagged)} logs with a tagged one"

    checks.run("get_scenarios_from_db on every log", scenario_rows)
    for db, row in list(tagged.items())[:num_logs]:
        info = nuplan.ScenarioExtractionInfo(scenario_name=row["scenario_type"], scenario_duration=15.0,
                                             extraction_offset=-3.0, subsample_ratio=0.5)
        scenario = checks.run(f"{db.name}: NuPlanScenario", lambda db=db, row=row, info=info: nuplan.NuPlanScenario(
            data_root=str(db.parent), log_file_load_path=str(db), initial_lidar_token=row["token"].hex(),
            initial_lidar_timestamp=row["timestamp"], scenario_type=row["scenario_type"], map_root=map_root,
            map_version=MAP_VERSION, map_name=map_of[db], scenario_extraction_info=info,
            ego_vehicle_parameters=nuplan.get_pacifica_parameters(), sensor_root=None))
        if scenario is not None:
            checks.run(f"{db.name}: scenario queries", lambda scenario=scenario, db=db: _scenario(
                scenario, apis.get(map_of[db]), nuplan.SemanticMapLayer))


def main() -> int:
    args = parse_args()
    nuplan = import_devkit(args.devkit)
    # the devkit casts the NULL half of baseline_paths.lane_fid / lane_connector_fid to int on every lane lookup
    # (as on the released maps): thousands of identical warnings
    warnings.filterwarnings("ignore", message="invalid value encountered in cast", category=RuntimeWarning)
    checks = Checks()
    dbs = sorted((args.export / "splits").glob("*/*.db"))
    map_of = {db: _query(db, "SELECT map_version FROM log")[0][0] for db in dbs}
    with tempfile.TemporaryDirectory() as scratch:
        map_root = str(Path(scratch) / "maps")
        shutil.copytree(args.export / "maps", map_root)
        apis = check_maps(checks, nuplan, map_root, sorted(set(map_of.values())))
        check_logs(checks, nuplan, map_root, map_of, apis, args.logs)
    failed = [r for r in checks.results if not r["ok"]]
    print(f"{len(checks.results) - len(failed)} passed, {len(failed)} failed")
    if args.json is not None:
        args.json.write_text(json.dumps(checks.results, indent=1))
    return 1 if failed else 0


def _initialised(api: Any) -> Any:
    api.initialize_all_layers()
    return api


def _all(api: Any, layer: Any) -> list[Any]:
    return [api.get_map_object(str(fid), layer) for fid in api._get_vector_map_layer(layer)["fid"].tolist()]


def _direction(api: Any, layers: Any) -> str:
    joined = 0
    connectors = _all(api, layers.LANE_CONNECTOR)
    for c in connectors:
        path = c.baseline_path.discrete_path
        before = c.incoming_edges[0].baseline_path.discrete_path[-1]
        after = c.outgoing_edges[0].baseline_path.discrete_path[0]
        ok = (math.hypot(before.x - path[0].x, before.y - path[0].y) < JOIN_TOLERANCE_M
              and math.hypot(after.x - path[-1].x, after.y - path[-1].y) < JOIN_TOLERANCE_M)
        for obj in (c, c.incoming_edges[0]):
            obj.left_boundary, obj.right_boundary, obj.polygon  # noqa: B018  (each loads a layer)
        joined += ok
    for block in _all(api, layers.ROADBLOCK) + _all(api, layers.ROADBLOCK_CONNECTOR):
        block.interior_edges, block.incoming_edges, block.outgoing_edges, block.polygon  # noqa: B018
    if joined != len(connectors):
        raise AssertionError(f"{len(connectors) - joined} of {len(connectors)} connectors do not join their lanes")
    return f"{joined} of {len(connectors)} connectors join their incoming and outgoing lanes"


def _scenario(scenario: Any, api: Any, layers: Any) -> str:
    n = scenario.get_number_of_iterations()
    for k in (0, n - 1):
        scenario.get_ego_state_at_iteration(k)
        scenario.get_tracked_objects_at_iteration(k)
        list(scenario.get_traffic_light_status_at_iteration(k))
    route = scenario.get_route_roadblock_ids()
    if not route:
        raise AssertionError("empty route")
    if api is not None:
        unknown = [rid for rid in route if api.get_map_object(rid, layers.ROADBLOCK) is None
                   and api.get_map_object(rid, layers.ROADBLOCK_CONNECTOR) is None]
        if unknown:
            raise AssertionError(f"route ids {unknown} are neither roadblocks nor roadblock connectors of the map")
    scenario.get_mission_goal()
    scenario.get_lidar_to_ego_transform()
    expert = list(scenario.get_expert_ego_trajectory())
    past = list(scenario.get_past_tracked_objects(iteration=0, time_horizon=1.0))
    future = list(scenario.get_future_tracked_objects(iteration=0, time_horizon=2.0))
    return (f"{n} iterations, route {' '.join(route)}, expert {len(expert)} states, past {len(past)} / future "
            f"{len(future)} frames of objects")


if __name__ == "__main__":
    sys.exit(main())
