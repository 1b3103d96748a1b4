"""JSON files as trustloc writes and reads them: never a bare NaN or Infinity (which is not
JSON), and a file that is not the object it should be is an error naming it."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from .atomic import atomic_write_text
from .errors import DataError


class JsonFileError(DataError):
    """A JSON file that cannot be used; the message names the file."""


def finite(value):
    """`value` with every NaN or ±inf float replaced by None (JSON's null), recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def dumps(value, indent: int | None = 1, **kwargs) -> str:
    return json.dumps(finite(value), indent=indent, allow_nan=False, ensure_ascii=False,
                      **kwargs)


def write_json(path: str | os.PathLike, value, indent: int | None = 1, **kwargs) -> None:
    """Write `value` atomically as UTF-8 JSON (non-finite floats as null)."""
    atomic_write_text(path, dumps(value, indent=indent, **kwargs))


def read_json_object(path: str | os.PathLike, what: str, error=JsonFileError) -> dict:
    """The JSON object in `path`; anything else (missing, not UTF-8, not JSON, a list, null,
    a string) raises `error` naming the file and `what` it should hold."""
    path = Path(path)
    try:
        value = json.loads(path.read_text(encoding="utf-8"))  # NaN: checked per field
    except OSError as err:
        raise error(f"{path}: cannot read {what}: {err.strerror or err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise error(f"{path}: not valid JSON ({what}): {err}") from None
    if not isinstance(value, dict):
        raise error(f"{path}: expected a JSON object ({what}), got "
                    f"{type(value).__name__ if value is not None else 'null'}")
    return value


def field(data: dict, key: str, kind, path, error=JsonFileError, default=...):
    """`data[key]` checked to be of `kind` (a type or tuple of types); a missing key gives
    `default` when one is given. bool is never taken for a number."""
    if key not in data:
        if default is ...:
            raise error(f"{path}: missing field {key!r}")
        return default
    value = data[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise error(f"{path}: field {key!r} must be {names}, got {value!r}")
    return value
