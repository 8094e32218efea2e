"""The layer order of docs/architecture.md, checked on every import of the packages (lazy ones too).

- an import points to a module of the same layer or of a lower one;
- a source never imports another source (synthetic ↔ nuplan);
- nothing inside a package imports from that package's `__init__`;
- no module imports another module's private (`_name`) names.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tiwm_data", "tiwm_bench")

#: Bottom first. A module belongs to the layer of the longest prefix that names it or a package above it.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundation", ("tiwm_data.errors", "tiwm_data.checks", "tiwm_data.constants", "tiwm_data.geometry",
                    "tiwm_data.version",
                    "tiwm_data.boxes", "tiwm_data.safe_paths", "tiwm_data.locking", "tiwm_data.schema",
                    "tiwm_data.schemas",
                    "tiwm_data.writer", "tiwm_data.integrity", "tiwm_data.executors", "tiwm_data.ray_executor",
                    "tiwm_data.raster.config",
                    "tiwm_data.console")),
    ("scenario model", ("tiwm_data.scenario", "tiwm_data.tables", "tiwm_data.dataset")),
    ("sources", ("tiwm_data.synthetic", "tiwm_data.nuplan.db_schema", "tiwm_data.nuplan.files",
                 "tiwm_data.nuplan.gpkg", "tiwm_data.nuplan.gpkg_format", "tiwm_data.nuplan.logs",
                 "tiwm_data.nuplan.map_layers", "tiwm_data.nuplan.maps", "tiwm_data.nuplan.scenarios",
                 "tiwm_data.nuplan.source", "tiwm_data.nuplan.sqlite_ro", "tiwm_data.nuplan")),
    ("exporter", ("tiwm_data.nuplan.export",)),
    ("build", ("tiwm_data.sources", "tiwm_data.build")),
    ("samples and rasters", ("tiwm_data.samples", "tiwm_data.raster", "tiwm_data.raster.rasterize",
                             "tiwm_data.raster.cache",
                             "tiwm_data.loaders", "tiwm_data.stats", "tiwm_data.info", "tiwm_data.show",
                             "tiwm_data.validate")),
    ("data commands", ("tiwm_data.cli", "tiwm_data")),
    ("bench foundation", ("tiwm_bench.registry", "tiwm_bench.metrics", "tiwm_bench.losses", "tiwm_bench.resnet",
                          "tiwm_bench.batching", "tiwm_bench.diagnostics", "tiwm_bench.checkpoint",
                          "tiwm_bench.seeding", "tiwm_bench.run_dir", "tiwm_bench.significance",
                          "tiwm_bench.labels")),
    ("model", ("tiwm_bench.model", "tiwm_bench.variants", "tiwm_bench.profiles", "tiwm_bench.intent_target",
               "tiwm_bench.inference")),
    ("planners and scoring", ("tiwm_bench.baselines", "tiwm_bench.collision", "tiwm_bench.evaluation")),
    ("training", ("tiwm_bench.training", "tiwm_bench.train", "tiwm_bench.mlp_baseline")),
    ("evaluation runs", ("tiwm_bench.eval_run",)),
    ("reports and ablations", ("tiwm_bench.report", "tiwm_bench.ablations")),
    ("bench commands", ("tiwm_bench.cli", "tiwm_bench")),
)
SOURCES = ("tiwm_data.synthetic", "tiwm_data.nuplan")
EXPORTERS = ("tiwm_data.nuplan.export",)


def _inside(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def layer_of(module: str) -> int:
    """The layer of the longest prefix that names `module` or a package above it (a top-level package
    names only its own `__init__`, so a new module must be placed)."""
    matches = [(len(p), index) for index, (_, prefixes) in enumerate(LAYERS) for p in prefixes
               if module == p or p not in PACKAGES and _inside(module, p)]
    if not matches:
        raise KeyError(f"{module}: in no layer of tests/test_architecture.py (add it, and to docs/architecture.md)")
    return max(matches)[1]


def source_of(module: str) -> str | None:
    if any(_inside(module, e) for e in EXPORTERS):
        return None
    return next((s for s in SOURCES if _inside(module, s)), None)


def modules(root: Path = ROOT) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def project_imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, imported names) of every import of the project in the file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] in PACKAGES:
            out.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names if a.name.split(".")[0] in PACKAGES]
    return out


def _target(imported: str, names: list[str], known: dict[str, Path]) -> list[str]:
    """The modules an import reaches: `from pkg import mod` reaches pkg.mod where that is a module."""
    reached = [f"{imported}.{n}" for n in names if f"{imported}.{n}" in known]
    return reached if reached and len(reached) == len(names) else [imported]


def violations(root: Path = ROOT) -> list[str]:
    known = modules(root)
    problems = []
    for module, path in known.items():
        where = layer_of(module)
        package_init = module.split(".")[0]
        for line, imported, names in project_imports(path):
            at = f"{path.relative_to(root)}:{line}"
            for target in _target(imported, names, known):
                if target not in known:
                    problems.append(f"{at}: imports {target}, which is no module")
                    continue
                if layer_of(target) > where:
                    problems.append(f"{at}: {module} ({LAYERS[where][0]}) imports {target} "
                                    f"({LAYERS[layer_of(target)][0]}), a higher layer")
                mine, theirs = source_of(module), source_of(target)
                if mine and theirs and mine != theirs:
                    problems.append(f"{at}: source {mine} imports source {theirs}")
                if target == package_init and module != package_init:
                    problems.append(f"{at}: {module} imports from its package's __init__")
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and imported != module:
                problems.append(f"{at}: imports private names {private} of {imported}")
    return problems


def test_every_module_is_in_a_layer() -> None:
    for module in modules():
        layer_of(module)  # raises, naming the module


def test_imports_point_down_the_layers() -> None:
    assert violations() == []


def test_the_check_catches_each_kind_of_violation(tmp_path: Path) -> None:
    files = {
        "tiwm_data/errors.py": "from tiwm_data.samples import SampleSpec\n",  # foundation -> samples
        # lazy, and one source importing another
        "tiwm_data/synthetic/log.py": "def f():\n    from tiwm_data.nuplan.maps import MapIndex\n",
        "tiwm_data/dataset.py": "from tiwm_data import __version__\n",  # the package __init__
        "tiwm_bench/train.py": "from tiwm_bench.metrics import _check\n",  # a private name
        "tiwm_data/samples.py": "", "tiwm_data/nuplan/maps.py": "", "tiwm_data/__init__.py": "",
        "tiwm_bench/metrics.py": "", "tiwm_data/synthetic/__init__.py": "", "tiwm_data/nuplan/__init__.py": "",
        "tiwm_bench/__init__.py": "",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    found = violations(tmp_path)
    assert len(found) == 5, found  # the __init__ import is also an upward one
    assert any("a higher layer" in f and "tiwm_data/errors.py:1" in f for f in found)
    assert any("a higher layer" in f and "tiwm_data/dataset.py:1" in f for f in found)
    assert any("source tiwm_data.synthetic imports source tiwm_data.nuplan" in f for f in found)
    assert any("imports from its package's __init__" in f for f in found)
    assert any("private names ['_check']" in f for f in found)


def test_a_module_takes_the_layer_of_its_longest_prefix_and_a_new_one_must_be_placed() -> None:
    names = [name for name, _ in LAYERS]
    assert names[layer_of("tiwm_data.nuplan.export.some_writer")] == "exporter"  # not "sources" (tiwm_data.nuplan)
    assert names[layer_of("tiwm_data.raster.config")] == "foundation"
    assert names[layer_of("tiwm_data.raster.rasterize")] == "samples and rasters"
    assert names[layer_of("tiwm_data")] == "data commands"
    with pytest.raises(KeyError, match="tiwm_data.brand_new: in no layer"):
        layer_of("tiwm_data.brand_new")
