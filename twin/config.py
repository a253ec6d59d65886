"""Config dataclasses from TOML: one loader, validated on load, saved next to every output.

Usage::

    @dataclass
    class TrainConfig:
        lr: float = 1e-4
        epochs: int = 10

    cfg = load_config(TrainConfig, "training/vit_lstm.toml")   # ConfigError names file + field
    save_config(cfg, out_dir / "config.toml")

Nested dataclasses map to TOML tables; tuples/lists map to arrays. A field's type decides the
conversion (int, float, str, bool, tuple, list, Optional, nested dataclass). Unknown keys are
errors (a typo must not silently fall back to a default). ``extends = "other.toml"`` at the top
starts from another config and changes only what the file sets. A dataclass may define
``validate(self) -> None`` raising ValueError; its message is reported with the file. It may also
define a classmethod ``migrate(data: dict) -> dict`` that moves the keys of an older layout of its
fields into the current one before they are read (ValueError: reported like ``validate``'s).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the tomli backport (a dependency there)
    import tomli as tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad config value; the message names the file and the field."""


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{where}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _from_dict(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected an array, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        seq = [_convert(inner, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table")
        vt = args[1] if len(args) == 2 else Any
        return {str(k): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        return Path(value)
    return value


def _known_fields(unknown: set[str], fields: dict) -> str:
    """``known: [...]`` for a short dataclass; for a long one the close matches of the unknown keys."""
    if len(fields) <= 12:
        return f"known: {sorted(fields)}"
    import difflib

    close = list(dict.fromkeys(m for u in sorted(unknown)  # best match first
                               for m in difflib.get_close_matches(u, list(fields), n=2, cutoff=0.7)))
    hint = f"did you mean {' or '.join(repr(m) for m in close)}? " if close else ""
    return f"{hint}({len(fields)} known fields: {', '.join(sorted(fields)[:6])}, ...)"


def _from_dict(cls: type[T], data: dict, where: str) -> T:
    migrate = getattr(cls, "migrate", None)
    if callable(migrate):
        try:
            data = migrate(data)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}; {_known_fields(unknown, fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{where}.{name}" if where else name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required field '{name}'")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
    return obj


def config_from_dict(cls: type[T], data: dict, source: str = "<dict>") -> T:
    """Build and validate ``cls`` from a plain dict; errors name ``source`` and the field."""
    return _from_dict(cls, data, source)


EXTENDS = "extends"  # top-level key: the path (relative to this file) of a config this one changes


def _merged(base: dict, over: dict) -> dict:
    """``base`` with ``over``'s keys on top: tables merge key by key, anything else (arrays of tables
    included) replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """The TOML of ``path`` with its ``extends`` chain resolved."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    base = data.pop(EXTENDS, None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{path}: field '{EXTENDS}': expected a path, got {base!r}")
    base_path = path.parent / base
    if base_path.resolve() in seen + (path.resolve(),):
        raise ConfigError(f"{path}: field '{EXTENDS}': {base} extends itself")
    return _merged(_read_toml(base_path, seen + (path.resolve(),)), data)


def load_config(cls: type[T], path: str | os.PathLike) -> T:
    """Load ``cls`` from a TOML file; ConfigError names the file and the field. A top-level
    ``extends = "other.toml"`` (relative to the file) starts from that config: tables merge key by
    key, other values and arrays of tables replace."""
    path = Path(path)
    return _from_dict(cls, _read_toml(path), str(path))


def config_to_dict(obj: Any) -> Any:
    """A dataclass (tree) as plain TOML/JSON-able values."""
    if dataclasses.is_dataclass(obj):
        return {f.name: config_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [config_to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): config_to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        return obj.item()
    return obj


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: dict) -> str:
    """Serialise a dict (from config_to_dict) to TOML; None values are omitted."""
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")

    def emit(prefix: str, table: dict) -> None:
        lines.append("")
        lines.append(f"[{prefix}]")
        sub = []
        for k, v in table.items():
            if v is None:
                continue
            if isinstance(v, dict):
                sub.append((f"{prefix}.{k}", v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for p, t in sub:
            emit(p, t)

    for k, t in tables:
        emit(k, t)
    return "\n".join(lines).lstrip("\n") + "\n"


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and rename (no half-written files)."""
    _atomic_write(path, "w", text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """:func:`atomic_write_text` for bytes (images, archives)."""
    _atomic_write(path, "wb", data)


def _atomic_write(path: str | os.PathLike, mode: str, data: str | bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_config(obj: Any, path: str | os.PathLike) -> None:
    """Save a config dataclass as TOML next to an output (atomic)."""
    atomic_write_text(path, dumps_toml(config_to_dict(obj)))
