"""Shard schemas: load `tiwm_data/storage/schemas/*.json`, build pyarrow schemas, check tables and versions.

The JSON files are the language-neutral source of truth; this module only reads them, as package
data of `tiwm_data.storage.schemas` (the same whether installed or run from a checkout).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Final, Literal, TypeAlias, get_args

import pyarrow as pa

from tiwm_data.core.errors import SchemaError

#: Tables of a dataset, in the order they are written and listed.
TableName: TypeAlias = Literal["scenarios", "ego", "agents", "map_features", "traffic_lights"]
TABLE_NAMES: Final[tuple[TableName, ...]] = get_args(TableName)

#: Version every schema file carries; datasets with another major version are refused.
SCHEMA_VERSION: Final[str] = "2.0.0"

_ARROW_TYPES: Final[dict[str, pa.DataType]] = {
    "string": pa.string(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float64": pa.float64(),
    "bool": pa.bool_(),
    "list<float64>": pa.list_(pa.float64()),
    "list<string>": pa.list_(pa.string()),
}


@dataclass(frozen=True)
class ColumnSpec:
    """One column of a table schema.

    Attributes:
        name: column name, with its unit and frame as suffixes where it has them.
        type: arrow type name, one of the keys of `_ARROW_TYPES` (e.g. "list<float64>").
        nullable: whether nulls are allowed.
        unit: physical unit ("m", "m/s", "us", ...) or None.
        frame: coordinate frame ("world", "body") or None.
        description: meaning of the column.
    """

    name: str
    type: str
    nullable: bool
    unit: str | None
    frame: str | None
    description: str

    @property
    def arrow_type(self) -> pa.DataType:
        return _ARROW_TYPES[self.type]


@dataclass(frozen=True)
class TableSchema:
    """A table's schema as described by its JSON file.

    Attributes:
        table: table name (also its folder name in a dataset).
        version: semantic version "MAJOR.MINOR.PATCH".
        description: what one row is.
        sort_by: columns the rows are sorted by, most significant first.
        columns: columns in file order.
    """

    table: str
    version: str
    description: str
    sort_by: tuple[str, ...]
    columns: tuple[ColumnSpec, ...]

    @property
    def column_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    def column(self, name: str) -> ColumnSpec:
        for spec in self.columns:
            if spec.name == name:
                return spec
        raise SchemaError(f"table {self.table}: no column {name!r}")

    def arrow_schema(self) -> pa.Schema:
        return pa.schema(
            [pa.field(c.name, c.arrow_type, nullable=c.nullable) for c in self.columns]
        )


def parse_version(version: str, where: str) -> tuple[int, int, int]:
    """"1.2.3" -> (1, 2, 3); SchemaError naming `where` if malformed."""
    parts = version.split(".") if isinstance(version, str) else []
    if len(parts) != 3 or not all(p.isdigit() for p in parts):
        raise SchemaError(f"{where}: schema version {version!r} is not of the form MAJOR.MINOR.PATCH")
    return int(parts[0]), int(parts[1]), int(parts[2])


def check_version_compatible(found: str, where: str, expected: str = SCHEMA_VERSION) -> None:
    """Accept any version with the same major as `expected`; otherwise raise SchemaError."""
    if parse_version(found, where)[0] != parse_version(expected, "tiwm")[0]:
        raise SchemaError(
            f"{where}: dataset schema version {found} is incompatible with this tiwm's schema "
            f"version {expected} (major versions differ); rebuild the dataset or use a matching tiwm"
        )


def _schema_text(table: str) -> tuple[str, str]:
    """(file label, JSON text) of a table's schema file."""
    name = f"{table}.json"
    try:
        text = resources.files("tiwm_data.storage.schemas").joinpath(name).read_text(encoding="utf-8")
        return f"tiwm_data/storage/schemas/{name}", text
    except FileNotFoundError:
        raise SchemaError(f"schema file for table {table!r} not found ({name})") from None


def _parse_schema(label: str, text: str, table: str) -> TableSchema:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SchemaError(f"{label}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise SchemaError(f"{label}: must be a JSON object")
    for key in ("table", "version", "description", "sort_by", "columns"):
        if key not in doc:
            raise SchemaError(f"{label}: missing field {key!r}")
    if doc["table"] != table:
        raise SchemaError(f"{label}: field 'table' is {doc['table']!r}, expected {table!r}")
    parse_version(doc["version"], label)
    columns = []
    for i, col in enumerate(doc["columns"]):
        where = f"{label}: columns[{i}]"
        if not isinstance(col, dict) or not isinstance(col.get("name"), str):
            raise SchemaError(f"{where}: needs a string 'name'")
        if col.get("type") not in _ARROW_TYPES:
            raise SchemaError(
                f"{where} ({col['name']}): type {col.get('type')!r} is not one of {sorted(_ARROW_TYPES)}"
            )
        if not isinstance(col.get("nullable"), bool):
            raise SchemaError(f"{where} ({col['name']}): 'nullable' must be true or false")
        columns.append(
            ColumnSpec(
                name=col["name"],
                type=col["type"],
                nullable=col["nullable"],
                unit=col.get("unit"),
                frame=col.get("frame"),
                description=str(col.get("description", "")),
            )
        )
    schema = TableSchema(
        table=table,
        version=doc["version"],
        description=str(doc["description"]),
        sort_by=tuple(doc["sort_by"]),
        columns=tuple(columns),
    )
    names = schema.column_names
    if len(set(names)) != len(names):
        raise SchemaError(f"{label}: duplicate column names")
    missing = [k for k in schema.sort_by if k not in names]
    if missing:
        raise SchemaError(f"{label}: sort_by names unknown columns {missing}")
    return schema


@cache
def load_schema(table: TableName) -> TableSchema:
    """The schema of one table, read from its JSON file (cached)."""
    if table not in TABLE_NAMES:
        raise SchemaError(f"unknown table {table!r}; tables: {', '.join(TABLE_NAMES)}")
    label, text = _schema_text(table)
    schema = _parse_schema(label, text, table)
    if schema.version != SCHEMA_VERSION:
        raise SchemaError(
            f"{label}: version {schema.version} differs from the code's SCHEMA_VERSION {SCHEMA_VERSION}"
        )
    return schema


def arrow_schema(table: TableName) -> pa.Schema:
    """The pyarrow schema of one table."""
    return load_schema(table).arrow_schema()


def validate_arrow_schema(table: TableName, schema: pa.Schema, where: str) -> None:
    """Check column names, order and types of `schema` against the table's schema."""
    expected = load_schema(table)
    names = tuple(schema.names)
    if names != expected.column_names:
        missing = [n for n in expected.column_names if n not in names]
        extra = [n for n in names if n not in expected.column_names]
        detail = []
        if missing:
            detail.append(f"missing columns {missing}")
        if extra:
            detail.append(f"unexpected columns {extra}")
        if not detail:
            detail.append(f"columns out of order: {list(names)}")
        raise SchemaError(f"{where}: table {table}: {'; '.join(detail)}")
    for spec, field in zip(expected.columns, schema, strict=True):
        if not field.type.equals(spec.arrow_type):
            raise SchemaError(
                f"{where}: table {table}: column {spec.name} has type {field.type}, expected {spec.type}"
            )


def validate_table(table: TableName, data: pa.Table, where: str | None = None) -> None:
    """Check an arrow table against its schema: names, order, types, and no nulls where forbidden."""
    where = where or f"table {table}"
    validate_arrow_schema(table, data.schema, where)
    for spec in load_schema(table).columns:
        if spec.nullable:
            continue
        column = data.column(spec.name)
        if column.null_count:
            raise SchemaError(
                f"{where}: table {table}: column {spec.name} has {column.null_count} nulls but is "
                "not nullable"
            )
        if spec.type.startswith("list<"):
            # Arrow counts null list elements separately from null lists.
            flat = pa.chunked_array([chunk.flatten() for chunk in column.chunks], spec.arrow_type.value_type)
            if flat.null_count:
                raise SchemaError(
                    f"{where}: table {table}: column {spec.name} has null list elements"
                )
