"""The layout of docs/architecture.md, checked against the tree and every import (lazy ones too).

- each folder of a package is one layer, and holds exactly the modules the table lists;
- a package root holds only its `__init__.py` and the command line; every `__init__.py` holds a
  docstring and nothing else;
- an import points to a module of the same layer or of a lower one; a source never imports another;
- every imported name comes from the module that defines it (one import path per name), in the
  packages, the tests and the scripts; no module imports another's private (`_name`) names;
- no import cycle between modules.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tiwm_data", "tiwm_bench")
SOURCES = ("tiwm_data.synthetic", "tiwm_data.nuplan")
ROOT_MODULES = ("cli",)
TABLE_BEGIN, TABLE_END = "<!-- layers: begin -->", "<!-- layers: end -->"


@dataclass(frozen=True)
class Folder:
    """One row of the layer table: a folder (`tiwm_data/core`, or a package root) and its modules."""

    layer: str
    folder: str
    modules: frozenset[str]


def read_layer_table(doc: Path = ROOT / "docs" / "architecture.md") -> tuple[Folder, ...]:
    """The table between the markers, top layer first as written; returned bottom layer first."""
    text = doc.read_text(encoding="utf-8")
    body = text[text.index(TABLE_BEGIN) + len(TABLE_BEGIN):text.index(TABLE_END)]
    rows = []
    for line in body.strip().splitlines()[2:]:  # the head and its rule
        layer, folder, modules = (cell.strip() for cell in line.strip().strip("|").split("|"))
        names = frozenset(m.strip(" `") for m in modules.split(",") if m.strip(" `"))
        rows.append(Folder(layer, folder.strip("`").rstrip("/"), names))
    return tuple(reversed(rows))


def modules(root: Path = ROOT) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def folder_of(relative: Path) -> tuple[str, str]:
    """(folder, entry) of a file: `tiwm_data/core/errors.py` -> ("tiwm_data/core", "errors"); a package's
    `__init__.py` is the entry "__init__" of its own folder, a deeper package (`tiwm_data/storage/schemas/`)
    the entry "schemas/" of its first-level folder; a root module's folder is the package root."""
    parts = relative.parts
    if len(parts) == 2:
        return parts[0], relative.stem
    folder = f"{parts[0]}/{parts[1]}"
    if len(parts) == 3:
        return folder, relative.stem
    return folder, parts[2] + "/"


class Layers:
    def __init__(self, table: tuple[Folder, ...], known: dict[str, Path] | None = None, root: Path = ROOT) -> None:
        self.table = table
        self.names = list(dict.fromkeys(row.layer for row in table))  # bottom first
        self.index = {row.folder: self.names.index(row.layer) for row in table}
        self.known = known or {}
        self.root = root

    def layer_of(self, module: str) -> int:
        """The row of the module's folder, bottom first (KeyError naming the module if it has none)."""
        path = self.known.get(module)
        relative = path.relative_to(self.root) if path else Path(module.replace(".", "/") + ".py")
        folder, _ = folder_of(relative)
        if folder not in self.index:
            raise KeyError(f"{module}: its folder {folder}/ is in no row of the layer table in docs/architecture.md")
        return self.index[folder]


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


def defined_names(path: Path) -> set[str]:
    """Names a module defines at its top level (inside `if` / `try` blocks too), imports excluded."""
    names: set[str] = set()
    pending = list(ast.parse(path.read_text(encoding="utf-8")).body)
    while pending:
        node = pending.pop()
        if isinstance(node, (ast.If, ast.Try)):
            pending += node.body + node.orelse + getattr(node, "finalbody", [])
            pending += [stmt for handler in getattr(node, "handlers", []) for stmt in handler.body]
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
    return names


def _targets(imported: str, names: list[str], known: dict[str, Path]) -> list[str]:
    """The modules an import reaches: `from pkg import mod` reaches pkg.mod where that is a module."""
    reached = [f"{imported}.{n}" for n in names if f"{imported}.{n}" in known]
    return reached if reached and len(reached) == len(names) else [imported]


def name_problems(path: Path, at_root: Path, known: dict[str, Path], defined: dict[str, set[str]]) -> list[str]:
    """Imports in `path` of a name from a module that does not define it (a re-export), or of a private name."""
    problems = []
    module_of_path = {p: m for m, p in known.items()}.get(path)
    for line, imported, names in project_imports(path):
        at = f"{path.relative_to(at_root)}:{line}"
        if imported not in known:
            problems.append(f"{at}: imports {imported}, which is no module")
            continue
        for name in names:
            if f"{imported}.{name}" in known:
                continue
            if name not in defined[imported]:
                problems.append(f"{at}: imports {name} from {imported}, which does not define it")
            elif name.startswith("_") and not name.startswith("__") and imported != module_of_path:
                problems.append(f"{at}: imports private name {name} of {imported}")
    return problems


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return cycles


def layout_problems(root: Path, layers: Layers) -> list[str]:
    """Folders and files against the table: every folder listed, its modules exactly the listed ones,
    nothing at a package root but the `__init__` and the command line, `__init__`s only docstrings."""
    problems = []
    present: dict[str, set[str]] = {}
    for path in modules(root).values():
        folder, entry = folder_of(path.relative_to(root))
        present.setdefault(folder, set())
        if entry == "__init__":
            continue
        if folder not in PACKAGES or entry in ROOT_MODULES:
            present[folder].add(entry)
        else:
            problems.append(f"{path.relative_to(root)}: a module at the package root (only __init__.py and "
                            f"{', '.join(m + '.py' for m in ROOT_MODULES)} belong there)")
    for _module, path in modules(root).items():
        if path.name != "__init__.py":
            continue
        body = ast.parse(path.read_text(encoding="utf-8")).body
        if not (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)) or len(body) > 1:
            problems.append(f"{path.relative_to(root)}: an __init__.py holds a docstring and nothing else")
    for row in layers.table:
        found = present.pop(row.folder, set())
        if found != row.modules:
            problems.append(f"{row.folder}/: the layer table lists {sorted(row.modules)}, "
                            f"the tree holds {sorted(found)}")
    problems += [f"{folder}/: in no row of the layer table" for folder in sorted(present)]
    return problems


def violations(root: Path = ROOT, table: tuple[Folder, ...] | None = None) -> list[str]:
    known = modules(root)
    layers = Layers(read_layer_table() if table is None else table, known, root)
    defined = {m: defined_names(p) for m, p in known.items()}
    problems = layout_problems(root, layers)
    graph: dict[str, set[str]] = {m: set() for m in known}
    placed = {m for m in known if folder_of(known[m].relative_to(root))[0] in layers.index}  # others: reported
    for module, path in known.items():
        if module not in placed:
            continue
        where = layers.layer_of(module)
        for line, imported, names in project_imports(path):
            at = f"{path.relative_to(root)}:{line}"
            for target in _targets(imported, names, known):
                if target not in known:
                    continue  # name_problems reports it
                graph[module].add(target)
                if target in placed and layers.layer_of(target) > where:
                    problems.append(f"{at}: {module} ({layers.names[where]}) imports {target} "
                                    f"({layers.names[layers.layer_of(target)]}), a higher layer")
                mine = next((s for s in SOURCES if module == s or module.startswith(s + ".")), None)
                theirs = next((s for s in SOURCES if target == s or target.startswith(s + ".")), None)
                if mine and theirs and mine != theirs:
                    problems.append(f"{at}: source {mine} imports source {theirs}")
    users = [*known.values(), *sorted((root / "tests").glob("*.py")), *sorted((root / "scripts").rglob("*.py"))]
    for path in users:
        problems += name_problems(path, root, known, defined)
    problems += [f"an import cycle: {' -> '.join(cycle)}" for cycle in import_cycles(graph)]
    return problems


def test_the_tree_and_every_import_follow_the_layer_table() -> None:
    assert violations() == []


def test_the_table_names_each_layer_once_and_folders_in_order() -> None:
    table = read_layer_table()
    assert len({row.folder for row in table}) == len(table)
    layers = [row.layer for row in table]
    assert [name for i, name in enumerate(layers) if i == 0 or layers[i - 1] != name] == list(dict.fromkeys(layers)), \
        "the rows of one layer sit together"
    assert [row.folder.split("/")[0] for row in table] == sorted((row.folder.split("/")[0] for row in table),
                                                               key=PACKAGES.index), "tiwm_data's layers lie below"


TINY_TABLE = (
    Folder("foundation", "tiwm_data/core", frozenset({"errors", "checks"})),
    Folder("sources", "tiwm_data/synthetic", frozenset({"log"})),
    Folder("sources", "tiwm_data/nuplan", frozenset({"maps"})),
    Folder("samples", "tiwm_data/dataset", frozenset({"samples", "reader"})),
    Folder("data commands", "tiwm_data", frozenset({"cli"})),
    Folder("bench commands", "tiwm_bench", frozenset()),
    Folder("bench foundation", "tiwm_bench/metrics", frozenset({"open_loop"})),
    Folder("training", "tiwm_bench/training", frozenset({"train"})),
)


def _write_tree(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


def test_the_check_catches_each_kind_of_violation(tmp_path: Path) -> None:
    doc = '"""A folder."""\n'
    _write_tree(tmp_path, {
        "tiwm_data/__init__.py": doc, "tiwm_data/cli.py": "", "tiwm_bench/__init__.py": doc,
        "tiwm_data/core/__init__.py": doc, "tiwm_data/synthetic/__init__.py": doc, "tiwm_data/nuplan/__init__.py": doc,
        "tiwm_data/dataset/__init__.py": "from tiwm_data.core.errors import E\n",  # code in an __init__
        "tiwm_bench/metrics/__init__.py": doc, "tiwm_bench/training/__init__.py": doc,
        "tiwm_data/core/errors.py": "from tiwm_data.dataset.reader import Reader\nclass E: ...\n",  # upward
        "tiwm_data/core/checks.py": "from tiwm_data.core.errors import E\n",
        "tiwm_data/synthetic/log.py": "def f():\n    from tiwm_data.nuplan.maps import MapIndex\n",  # source -> source
        "tiwm_data/nuplan/maps.py": "MapIndex = 1\n",
        "tiwm_data/dataset/samples.py": "from tiwm_data.core.checks import E\nclass Spec: ...\n",  # a re-export
        "tiwm_data/dataset/reader.py": "class Reader: ...\n",
        "tiwm_data/stray.py": "",  # a module at the root
        "tiwm_data/raster/__init__.py": doc,  # a folder in no row
        "tiwm_bench/metrics/open_loop.py": "def _check(): ...\nfrom tiwm_bench.training.train import run\n",
        "tiwm_bench/training/train.py": "from tiwm_bench.metrics.open_loop import _check\ndef run(): ...\n",
    })
    found = violations(tmp_path, TINY_TABLE)
    expected = [
        "tiwm_data/stray.py: a module at the package root",
        "tiwm_data/dataset/__init__.py: an __init__.py holds a docstring and nothing else",
        "tiwm_data/raster/: in no row of the layer table",
        "tiwm_data/core/errors.py:1: tiwm_data.core.errors (foundation) imports tiwm_data.dataset.reader",
        "tiwm_data/synthetic/log.py:2: source tiwm_data.synthetic imports source tiwm_data.nuplan",
        "tiwm_data/dataset/samples.py:1: imports E from tiwm_data.core.checks, which does not define it",
        "tiwm_bench/training/train.py:1: imports private name _check of tiwm_bench.metrics.open_loop",
        "an import cycle: tiwm_bench.metrics.open_loop -> tiwm_bench.training.train",
    ]
    for text in expected:
        assert any(f.startswith(text) for f in found), (text, found)
    assert len(found) == len(expected) + 1, found  # open_loop also imports training, a higher layer


DOC_IMPORT = re.compile(r"^\s*from (tiwm_(?:data|bench)[\w.]*) import ([\w, ]+?)\s*(?:#.*)?$", re.MULTILINE)


def doc_import_problems(root: Path = ROOT) -> list[str]:
    """The imports written in README.md, docs/*.md and the docstrings' examples, checked as the code's are:
    each name from the module that defines it."""
    known = modules(root)
    problems = []
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md")), *known.values(),
                *sorted((root / "scripts").rglob("*.py"))]:
        text = doc.read_text(encoding="utf-8")
        for match in DOC_IMPORT.finditer(text):
            module = match.group(1)
            names = [n.split(" as ")[0].strip() for n in match.group(2).split(",") if n.strip()]
            line = text.count("\n", 0, match.start()) + 1
            if module not in known:
                problems.append(f"{doc.relative_to(root)}:{line}: imports {module}, which is no module")
                continue
            defined = defined_names(known[module])
            problems += [f"{doc.relative_to(root)}:{line}: imports {n} from {module}, which does not define it"
                         for n in names if n not in defined and f"{module}.{n}" not in known]
    return problems


def test_the_imports_the_docs_and_docstrings_show_are_real() -> None:
    assert doc_import_problems() == []


def test_a_folder_listed_with_other_modules_than_it_holds_is_reported(tmp_path: Path) -> None:
    doc = '"""A folder."""\n'
    _write_tree(tmp_path, {"tiwm_data/__init__.py": doc, "tiwm_bench/__init__.py": doc, "tiwm_data/cli.py": "",
                           "tiwm_data/core/__init__.py": doc, "tiwm_data/core/errors.py": "",
                           "tiwm_data/core/extra.py": ""})
    table = (Folder("foundation", "tiwm_data/core", frozenset({"errors", "checks"})),
             Folder("data commands", "tiwm_data", frozenset({"cli"})),
             Folder("bench commands", "tiwm_bench", frozenset()))
    assert violations(tmp_path, table) == [
        "tiwm_data/core/: the layer table lists ['checks', 'errors'], the tree holds ['errors', 'extra']"]


def test_a_module_takes_its_folders_layer() -> None:
    layers = Layers(read_layer_table(), modules())
    assert layers.names[layers.layer_of("tiwm_data.export.log_writer")] == "exporter"
    assert layers.names[layers.layer_of("tiwm_data.storage.schemas")] == "storage"
    assert layers.names[layers.layer_of("tiwm_data.cli")] == "data commands"
    assert layers.names[layers.layer_of("tiwm_data")] == "data commands"
    with pytest.raises(KeyError, match="tiwm_data.brand_new.x: its folder tiwm_data/brand_new/ is in no row"):
        layers.layer_of("tiwm_data.brand_new.x")


def test_import_cycles_are_found_with_their_members() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert import_cycles(graph) == [["a", "b", "c"]]


def test_the_architecture_doc_names_every_folder_in_its_prose() -> None:
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    prose = text[text.index(TABLE_END):]
    missing = [row.folder for row in read_layer_table() if row.folder not in PACKAGES
               and not re.search(rf"`{re.escape(row.folder.split('/', 1)[1])}/`", prose)]
    assert missing == [], f"docs/architecture.md explains no folder {missing}"
