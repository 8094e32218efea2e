"""nuPlan logs and maps as a `ScenarioSource` (`NuPlanSource`): `tiwm-data build --source nuplan`.

    tiwm-data build --source nuplan --db-root nuplan-v1.1/splits/mini --map-root maps --out data/nuplan
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from tiwm_data.core.checks import is_number, require_int
from tiwm_data.core.constants import Split
from tiwm_data.core.errors import SourceError, TiwmError
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.nuplan.files import EXPORT_FILE, MAPS_INDEX_FILE
from tiwm_data.nuplan.logs import read_log, read_log_tags
from tiwm_data.nuplan.maps import load_map_index
from tiwm_data.nuplan.scenarios import Selection, WindowSpec, cut_windows, scenario_from_window
from tiwm_data.storage.safe_paths import check_name, inside


@dataclass(frozen=True)
class NuPlanConfig:
    """What a nuPlan build reads. Frozen; validated on construction.

    Attributes:
        db_root: directory of log `.db` files.
        map_root: nuPlan maps root (`nuplan-maps-v1.0.json`, `<map>/<version>/map.gpkg`).
        scenario_types: keep only windows tagged with these types (None: all).
        log_names: read only these logs (file stems; None: all).
        limit: at most this many scenarios (None: all).
        selection, history_s, duration_s, min_interval_s: how windows are chosen (see `WindowSpec`).
    """

    db_root: str
    map_root: str
    scenario_types: tuple[str, ...] | None = None
    log_names: tuple[str, ...] | None = None
    limit: int | None = None
    selection: Selection = "nuplan"
    history_s: float | None = None
    duration_s: float | None = None
    min_interval_s: float | None = None

    def __post_init__(self) -> None:
        require_int("NuPlanConfig.limit", self.limit, 1, none_ok=True)
        _ = self.window_spec  # validates the window fields

    @property
    def window_spec(self) -> WindowSpec:
        return WindowSpec(selection=self.selection, history_s=self.history_s, duration_s=self.duration_s,
                          scenario_types=self.scenario_types, min_interval_s=self.min_interval_s)


class NuPlanSource:
    """Scenarios cut from the nuPlan logs of `config.db_root`, one part per log.

    Parts are the log databases sorted by file name, so memory holds one log and one map at a time. With a
    limit, the scenarios are counted over the logs in file order (each log's windows counted once per build,
    in the process that ships the source to the workers). Splits: a `tiwm-export.json` written by
    `tiwm-data export-nuplan` two levels above the db root gives each log's split and each map's frame
    rotation; without it a log is "val" when the first byte of sha256(logfile) is below 26 (≈ 10 % of
    logs), else "train", and frame rotations are 0.
    """

    name = "nuplan"

    def __init__(self, config: NuPlanConfig) -> None:
        self.config = config
        root = Path(config.db_root)
        if not root.is_dir():
            raise SourceError(f"{root}: no such db root directory")
        logs = sorted(root.glob("*.db"))
        if config.log_names is not None:
            wanted = set(config.log_names)
            logs = [p for p in logs if p.stem in wanted]
        if not logs:
            raise SourceError(f"{root}: no log databases (*.db)"
                              + (" among the requested --logs" if config.log_names else ""))
        # The root and the file names, not Path objects: the source is pickled into every task, and a
        # list of 7,200 Paths took 98 ms per task to pickle and unpickle, a tuple of their names 1.7 ms.
        self.log_root = root
        self.log_names = tuple(p.name for p in logs)
        # With a limit: for each part, the windows of the logs before it (see `_windows_before`).
        self._before: tuple[int | TiwmError, ...] | None = None

    def __getstate__(self) -> dict[str, Any]:
        """What a task carries: with a limit, the counts of `_windows_before`, worked out here (in the process that
        ships the source to the workers, once) so that no worker reads the earlier logs again."""
        if self.config.limit is not None:
            self._windows_before(0)
        return dict(self.__dict__)

    @property
    def logs(self) -> list[Path]:
        """The log databases, in file order (one part each)."""
        return [self.log_root / name for name in self.log_names]

    @classmethod
    def from_config_dict(cls, data: dict[str, Any]) -> NuPlanSource:
        fields = {k: v for k, v in data.items() if k != "source"}
        for name in ("scenario_types", "log_names"):
            if fields.get(name) is not None:
                fields[name] = tuple(fields[name])
        return cls(NuPlanConfig(**fields))

    def config_dict(self) -> dict[str, Any]:
        return {"source": self.name, **asdict(self.config)}

    def fingerprint(self) -> dict[str, Any]:
        return {"reader": "tiwm_data.nuplan", "logs": {p.name: _sha256(p) for p in self.logs}}

    def num_parts(self) -> int:
        return len(self.log_names)

    def part_scenarios(self, part_index: int) -> Iterator[Scenario]:
        path = self.log_root / self.log_names[part_index]
        log = read_log(path)
        spec = self.config.window_spec
        windows = cut_windows(log.ego.timestamp_us, log.tags, log.offered, spec)
        if self.config.limit is not None:
            windows = windows[:max(0, self.config.limit - self._windows_before(part_index))]
        if not windows:
            return
        gpkg, version = _map_file(Path(self.config.map_root), log.map_name, path)
        map_index = load_map_index(gpkg)
        export_path = Path(self.config.db_root).resolve().parent.parent / EXPORT_FILE
        export = _export_document(str(export_path))
        split = _export_entry(export, export_path, "logs", log.logfile).get("split") or _hashed_split(log.logfile)
        rotation = _export_entry(export, export_path, "maps", log.map_name).get("frame_rotation_rad", 0.0)
        if not is_number(rotation) or not math.isfinite(rotation):
            raise SourceError(f"{export_path}: maps.{log.map_name}.frame_rotation_rad: {rotation!r} is not a "
                              "finite number")
        scenarios = [scenario_from_window(log, window, map_index, split=split, map_version=version, spec=spec,
                                          frame_rotation_rad=float(rotation)) for window in windows]
        yield from sorted(scenarios, key=lambda s: s.meta.scenario_id)

    def _windows_before(self, part_index: int) -> int:
        """The windows of the logs before part `part_index` in file order, which use up the limit first
        (deterministic in any worker). They are counted once per source (a tuple of ints, small to pickle), from
        each log's timestamps and tags only, so a build reads every log's tags once, not once per later part.
        The error of the first earlier log that cannot be read is raised, as reading it here would."""
        if self._before is None:
            self._before = _count_windows_before(self.log_root, self.log_names, self.config.window_spec)
        before = self._before[part_index]
        if isinstance(before, TiwmError):
            raise type(before)(*before.args)
        return before


def _count_windows_before(root: Path, log_names: tuple[str, ...], spec: WindowSpec) -> tuple[int | TiwmError, ...]:
    """For each log, the number of windows the logs before it hold, or the error reading the first of them that
    cannot be read (the last log's own windows are never needed)."""
    before: list[int | TiwmError] = [0]
    for name in log_names[:-1]:
        total = before[-1]
        if not isinstance(total, TiwmError):
            try:
                total += len(cut_windows(*read_log_tags(root / name), spec))
            except TiwmError as exc:
                total = exc
        before.append(total)
    return tuple(before)


def _map_file(map_root: Path, map_name: str, log_path: Path) -> tuple[Path, str]:
    """The map.gpkg of `map_name` (the log's map_version, a name read_log checked) and its version,
    from nuPlan's map index; the version becomes a directory name, so it is checked too."""
    index_path = map_root / MAPS_INDEX_FILE
    maps_index = _maps_index(str(index_path))
    if map_name not in maps_index:
        raise SourceError(f"{log_path}: map {map_name!r} (log.map_version) is not in {index_path}")
    entry = maps_index[map_name]
    if not isinstance(entry, dict) or "version" not in entry:
        raise SourceError(f"{index_path}: map {map_name!r} has no \"version\"")
    where = f"{index_path}: map {map_name!r} \"version\""
    version = check_name(entry["version"], where, SourceError)
    gpkg = inside(map_root, f"{map_name}/{version}/map.gpkg", where, SourceError)
    if not gpkg.is_file():
        raise SourceError(f"{log_path}: its map {gpkg} does not exist")
    return gpkg, version


def _export_entry(document: dict[str, Any], path: Path, section: Literal["logs", "maps"], name: str) -> dict[str, Any]:
    """`document[section][name]` of tiwm-export.json, {} when absent; SourceError if it is not an object."""
    entries = document.get(section, {})
    entry = entries.get(name, {}) if isinstance(entries, dict) else None
    if not isinstance(entry, dict):
        raise SourceError(f"{path}: {section}.{name} is not an object")
    return entry


def _hashed_split(logfile: str) -> Split:
    return "val" if hashlib.sha256(logfile.encode()).digest()[0] < 26 else "train"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


@lru_cache(maxsize=4)
def _maps_index(path: str) -> dict[str, Any]:
    try:
        document = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SourceError(f"{path}: no nuPlan map index (is --map-root the maps directory?)") from None
    except (OSError, ValueError) as exc:
        raise SourceError(f"{path}: unreadable map index ({exc})") from None
    if not isinstance(document, dict):
        raise SourceError(f"{path}: not a nuPlan map index (expected an object of maps)")
    return document


@lru_cache(maxsize=4)
def _export_document(path: str) -> dict[str, Any]:
    """tiwm-export.json beside an exported db root, or {} for real nuPlan data."""
    try:
        document = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise SourceError(f"{path}: unreadable ({exc})") from None
    return document if isinstance(document, dict) else {}
