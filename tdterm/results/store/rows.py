"""A run's row read as input to check, not as a trusted object: the one reader of the runs
table for every command that reads runs (status, report, export, evaluate, verify) and for
``db merge``'s other database.

SQLite stores any value in any column, so a damaged or crafted database can hold text where a
number should be, a datetime without a date, or JSON that is not an object. Each column is read
raw (no SQLAlchemy result processing, which would raise mid-query) and parsed here in Python
against the model's declared type and nullability and, for the JSON columns, the shape the code
reads (a configuration is an object, test returns a list of numbers, ...). A row with any
column that does not parse is left out with one line naming the run and the column
(:class:`Rows`), and every other row is a detached :class:`~tdterm.results.store.models.Run` whose
attributes hold the types the code expects.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import JSON, DateTime, Float, Integer, LargeBinary, String, Text, select, type_coerce
from sqlalchemy.types import NullType

from tdterm.core.runs import read_seed_group
from tdterm.results.store.models import Policy, Run

__all__ = ["Rows", "parse_time", "read_policy", "read_runs"]


class _Malformed(ValueError):
    pass


def parse_time(value: Any) -> datetime | None:
    """A stored time (a datetime, or SQLite's text with or without microseconds) as a naive
    UTC datetime; None where it is none."""
    if value is None:
        return None
    if isinstance(value, datetime):
        parsed = value
    elif isinstance(value, str):
        try:
            parsed = datetime.fromisoformat(value.strip())
        except ValueError:
            raise _Malformed("is not a date and time") from None
    else:
        raise _Malformed("is not a date and time")
    return parsed.astimezone(timezone.utc).replace(tzinfo=None) if parsed.tzinfo else parsed


def _number(value: Any, integer: bool) -> Any:
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        raise _Malformed("is not an integer" if integer else "is not a number")
    return value if integer else float(value)


def _json(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray, memoryview)):
        raise _Malformed("is not JSON")
    if isinstance(value, str):
        try:
            return json.loads(value)
        except (ValueError, RecursionError):
            raise _Malformed("is not JSON") from None
    return value  # PostgreSQL's driver hands JSON back parsed


def _numbers(value: Any) -> Any:
    if value is not None and not (
        isinstance(value, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    ):
        raise _Malformed("is not a list of numbers")
    return value


def _obj(value: Any) -> Any:
    if value is not None and not isinstance(value, dict):
        raise _Malformed("is not a JSON object")
    return value


def _seed_group(value: Any) -> Any:
    if value is None:
        return None
    if not isinstance(value, list):
        raise _Malformed("is not a list")
    try:
        read_seed_group(value)
    except ValueError:
        raise _Malformed("is not a list of seeds or of [handler, sign, seed, hash]") from None
    return value


# The JSON columns' shapes, beyond being JSON.
_SHAPES: dict[str, Callable[[Any], Any]] = {
    "config": _obj,
    "hyperparameters": _obj,
    "test_returns": _numbers,
    "learning_curve": _numbers,
    "seed_group": _seed_group,
    "diagnostics": _obj,
    "handler_source": _obj,
    "provenance": _obj,
}


def _parse(column, value: Any) -> Any:
    kind = column.type
    if value is None:
        if column.key in ("id", "config", "hyperparameters"):
            raise _Malformed("is missing")
        return None
    if isinstance(kind, JSON):
        value = _json(value)
        return _SHAPES.get(column.key, lambda v: v)(value)
    if isinstance(kind, DateTime):
        return parse_time(value)
    if isinstance(kind, Integer):
        return _number(value, integer=True)
    if isinstance(kind, Float):
        return _number(value, integer=False)
    if isinstance(kind, (String, Text)):
        if not isinstance(value, str):
            raise _Malformed("is not text")
        return value
    if isinstance(kind, LargeBinary):
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise _Malformed("is not bytes")
        return bytes(value)
    return value


@dataclass
class Rows:
    """What a read gave: the rows that parse, and a line for each left out."""

    runs: list[Run] = field(default_factory=list)
    malformed: list[str] = field(default_factory=list)
    malformed_ids: list = field(default_factory=list)  # the id of each row left out, as stored


def read_runs(session, *, where: Iterable = (), columns: Iterable[str] | None = None) -> Rows:
    """The runs matching ``where`` (SQL conditions), in id order, each column of ``columns``
    (default: every one) parsed and checked; the id is always read."""
    wanted = None if columns is None else {"id", *columns}
    table = [c for c in Run.__table__.columns if wanted is None or c.key in wanted]
    statement = select(*[type_coerce(c, NullType()).label(c.key) for c in table]).where(*where).order_by(Run.id)
    out = Rows()
    for row in session.execute(statement).all():
        raw = dict(zip([c.key for c in table], row))
        values = {}
        try:
            for column in table:
                try:
                    values[column.key] = _parse(column, raw[column.key])
                except _Malformed as exc:
                    raise _Malformed(f"its stored {column.key} {exc}") from None
            if isinstance(values.get("test_median"), float) and math.isnan(values["test_median"]):
                values["test_median"] = None
        except _Malformed as exc:
            who = raw["id"] if isinstance(raw["id"], int) else repr(raw["id"])[:20]
            out.malformed.append(f"run {who}: {exc}; left out")
            out.malformed_ids.append(raw["id"])
            continue
        out.runs.append(Run(**values))
    return out


def read_policy(session, run_id: int) -> bytes | None:
    """A run's stored policy file, as bytes, or None where it has none; a ValueError where the
    stored value is not bytes (text is never taken for a file's name)."""
    value = session.execute(
        select(type_coerce(Policy.data, NullType())).where(Policy.run_id == run_id)
    ).scalar_one_or_none()
    if value is None:
        return None
    if not isinstance(value, (bytes, bytearray, memoryview)):
        raise ValueError(f"run {run_id}: its stored policy is not bytes (a {type(value).__name__})")
    return bytes(value)
