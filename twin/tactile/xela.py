"""xela_server WebSocket JSON frames: one parser and one serialiser for sim and real.

A frame (XELA ``xela_server`` 1.7/1.8 WebSocket output) has top-level ``message``
(frame counter), ``time`` (epoch s), ``sensors`` (count), ``type``, ``version``, ``sendtime`` and
one object per sensor keyed ``"1"``, ``"2"``, ... Each sensor object carries ``model``,
``taxels``, ``data`` (comma-separated 4-hex-digit values, x,y,z per taxel; real servers put raw
newlines inside it), ``integer`` (the same values as ints), optionally ``calibrated`` (N),
``temp`` (K), ``handedness`` and ``ups``.

:func:`parse_frame` accepts exactly that and raises only :class:`FrameError`, naming the field
(and for array fields the value index, taxel and axis), for any other input. Its time and memory
are bounded: the message is capped at :data:`MAX_FRAME_BYTES` and its bracket nesting at
:data:`MAX_JSON_DEPTH` *before* JSON parsing, integer literals at :data:`MAX_INT_DIGITS` digits.
"""
from __future__ import annotations

import json
import math
import re
import time as _time
from dataclasses import dataclass
from typing import Any

import numpy as np

from twin.hand.spec import N_TAXELS

MAX_FRAME_BYTES = 1 << 20  # 1 MiB cap per message (a 368-taxel frame is about 21 kB)
MAX_JSON_DEPTH = 16  # the format nests 3 deep (frame -> sensor -> list); deeper is not a frame
MAX_INT_DIGITS = 40  # longer integer literals are refused before int() sees them
MAX_COUNTER = 2**63 - 1  # ``message`` is a non-negative int64 counter
MAX_MODEL_CHARS = 64
TEMP_RANGE_K = (0.0, 1000.0)  # exclusive physical bounds for ``temp`` (Kelvin), far outside the sensor's range
AXES = "xyz"

_HEX = re.compile(r"[0-9A-Fa-f]{1,4}\Z", re.ASCII)
# a whole ``data`` string of valid values (one C-level match; the per-value loop only names a bad one)
_HEX_LIST = re.compile(r"[ \t\r\n]*[0-9A-Fa-f]{1,4}[ \t\r\n]*(?:,[ \t\r\n]*[0-9A-Fa-f]{1,4}[ \t\r\n]*)*\Z", re.ASCII)
_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"?', re.DOTALL)  # a JSON string (or an unterminated one, to the end)
_BRACKETS = np.zeros(256, np.int8)
_BRACKETS[[ord("["), ord("{")]] = 1
_BRACKETS[[ord("]"), ord("}")]] = -1


class FrameError(ValueError):
    """A malformed xela_server frame; the message names the field."""


@dataclass(frozen=True)
class XelaFrame:
    """One parsed sensor frame.

    counts (368, 3) uint16 raw counts in server order; forces_N (368, 3) float or None;
    temp_K (368,) float or None.
    """

    message: int
    time_s: float
    model: str
    counts: np.ndarray
    forces_N: np.ndarray | None = None
    temp_K: np.ndarray | None = None
    sensor: str = "1"


def _short(v: Any, n: int = 40) -> str:
    """``repr(v)`` cut to ``n`` characters (error messages stay bounded for any input)."""
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _desc(v: Any) -> str:
    """A JSON value for an error message: ``null``, ``true``, ``string '5'``, ``float inf``, ..."""
    if v is None or type(v) is bool:
        return json.dumps(v)
    return f"{_tname(v)} {_short(v)}"


def _tname(v: Any) -> str:
    return "null" if v is None else {bool: "bool", int: "int", float: "float", str: "string", list: "list",
                                     dict: "object"}.get(type(v), type(v).__name__)


class _JsonRefused(Exception):
    """Raised from inside ``json.loads`` hooks; turned into a FrameError by the caller."""


def _pairs(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise _JsonRefused(f"key {_short(k)} appears twice in one object")
        out[k] = v
    return out


def json_depth(text: str) -> int:
    """Deepest ``[``/``{`` nesting of ``text`` outside JSON strings (linear time, no recursion)."""
    return _scan(_STRING.sub("", text))[0]


def _scan(bare: str) -> tuple[int, int]:
    """(deepest bracket nesting, longest run of digits) of JSON text with its strings removed."""
    b = np.frombuffer(bare.encode("utf-8", "surrogatepass"), np.uint8)
    if b.size == 0:
        return 0, 0
    depth = int(np.cumsum(_BRACKETS[b], dtype=np.int64).max(initial=0))
    breaks = np.flatnonzero((b < 0x30) | (b > 0x39))  # positions of non-digits
    runs = np.diff(np.concatenate(([-1], breaks, [b.size]))) - 1
    return depth, int(runs.max(initial=0))


def _is_num(v: Any) -> bool:
    return type(v) is int or type(v) is float  # bool is an int subclass: excluded on purpose


def _real(v: Any, where: str, field: str, *, lo: float | None = None, lo_open: bool = False) -> float:
    """A finite JSON number (int or float, never bool or string) >= ``lo`` (> when ``lo_open``)."""
    if not _is_num(v):
        raise FrameError(f"{where}: field '{field}' must be a number, got {_desc(v)}")
    x = float(v)  # ints are bounded to MAX_INT_DIGITS digits: no OverflowError
    if not math.isfinite(x):
        raise FrameError(f"{where}: field '{field}' is not finite ({_short(v)})")
    if lo is not None and (x <= lo if lo_open else x < lo):
        raise FrameError(f"{where}: field '{field}' = {_short(v)} must be {'>' if lo_open else '>='} {lo:g}")
    return x


def _int(v: Any, where: str, field: str, lo: int, hi: int) -> int:
    if type(v) is not int:
        raise FrameError(f"{where}: field '{field}' must be an integer, got {_desc(v)}")
    if not lo <= v <= hi:
        raise FrameError(f"{where}: field '{field}' = {_short(v)} outside {lo}..{hi}")
    return v


def _str(v: Any, where: str, field: str) -> str:
    if type(v) is not str:
        raise FrameError(f"{where}: field '{field}' must be a string, got {_desc(v)}")
    return v


def _value_name(k: int, per: int) -> str:
    """'value 37 (taxel 12 y)' for flat x,y,z arrays, 'value 12 (taxel 12)' for per-taxel arrays."""
    return f"value {k} (taxel {k // 3} {AXES[k % 3]})" if per == 3 else f"value {k} (taxel {k})"


def _list(obj: dict, key: str, n: int, where: str) -> list:
    vals = obj[key]
    if type(vals) is not list:
        raise FrameError(f"{where}: field '{key}' must be a list, got {_tname(vals)}")
    if len(vals) != n:
        raise FrameError(f"{where}: field '{key}' has {len(vals)} values, expected {n}")
    return vals


def _float_array(obj: dict, key: str, n_taxels: int, per: int, where: str,
                 bounds: tuple[float, float] | None = None, unit: str = "") -> np.ndarray:
    """(n_taxels * per,) float64 of finite numbers (optionally inside the open interval ``bounds``)."""
    vals = _list(obj, key, n_taxels * per, where)
    if not set(map(type, vals)) <= {int, float}:  # bool is an int subclass, not int: refused here
        for k, v in enumerate(vals):
            if not _is_num(v):
                raise FrameError(f"{where}: field '{key}' {_value_name(k, per)}: expected a number, "
                                 f"got {_desc(v)}")
    arr = np.array(vals, dtype=np.float64)  # ints <= MAX_INT_DIGITS digits convert without overflow
    bad = ~np.isfinite(arr)
    if bounds is not None:
        with np.errstate(invalid="ignore"):
            bad |= ~((arr > bounds[0]) & (arr < bounds[1]))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        why = "is not finite" if not math.isfinite(arr[k]) else f"is outside ({bounds[0]:g}, {bounds[1]:g}){unit}"
        raise FrameError(f"{where}: field '{key}' {_value_name(k, per)}: {_short(vals[k])} {why}")
    return arr


def _load(text: str | bytes | bytearray | memoryview, source: str) -> Any:
    """Size, encoding and nesting checks, then ``json.loads`` (strict=False: raw newlines in strings)."""
    if isinstance(text, (bytes, bytearray, memoryview)):
        raw = bytes(text)
        if len(raw) > MAX_FRAME_BYTES:
            raise FrameError(f"{source}: frame of {len(raw)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FrameError(f"{source}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    elif not isinstance(text, str):
        raise FrameError(f"{source}: a frame is text or bytes, got {type(text).__name__}")
    elif len(text) > MAX_FRAME_BYTES:
        raise FrameError(f"{source}: frame of {len(text)} characters exceeds the {MAX_FRAME_BYTES} limit")
    depth, digits = _scan(_STRING.sub("", text))  # outside JSON strings
    if depth > MAX_JSON_DEPTH:
        raise FrameError(f"{source}: not valid JSON for a frame: nesting depth {depth} exceeds {MAX_JSON_DEPTH}")
    if digits > MAX_INT_DIGITS:  # before int() or float() see it: no OverflowError, bounded time
        raise FrameError(f"{source}: not valid JSON for a frame: a number literal of {digits} digits "
                         f"(more than {MAX_INT_DIGITS})")
    try:
        return json.loads(text, strict=False, object_pairs_hook=_pairs)
    except json.JSONDecodeError as exc:
        raise FrameError(f"{source}: not valid JSON ({exc.msg} at char {exc.pos})") from None
    except _JsonRefused as exc:
        raise FrameError(f"{source}: not valid JSON for a frame: {exc}") from None
    except (ValueError, RecursionError, MemoryError) as exc:  # e.g. a lone surrogate; kept as a FrameError
        raise FrameError(f"{source}: not valid JSON ({type(exc).__name__}: {_short(str(exc), 80)})") from None


def _check_top(doc: dict, source: str) -> tuple[int, float | None]:
    """The top-level fields: (message counter, top-level time or None)."""
    if "message" not in doc:
        raise FrameError(f"{source}: field 'message' (frame counter) is missing")
    msg = _int(doc["message"], source, "message", 0, MAX_COUNTER)
    t = _real(doc["time"], source, "time", lo=0.0) if "time" in doc else None
    if "sendtime" in doc:
        _real(doc["sendtime"], source, "sendtime", lo=0.0)
    if "sensors" in doc:
        _int(doc["sensors"], source, "sensors", 1, 0xFFFF)
    for key in ("type", "version"):
        if key in doc:
            _str(doc[key], source, key)
    return msg, t


def _hex_counts(raw: Any, n: int, where: str) -> np.ndarray:
    """``data``: n comma-separated 1..4-digit ASCII hex values (whitespace, e.g. raw newlines, allowed
    around each) -> (n,) int64."""
    if type(raw) is not str:
        raise FrameError(f"{where}: field 'data' must be a hex string, got {_tname(raw)}")
    parts = raw.split(",")
    if len(parts) != n:
        raise FrameError(f"{where}: field 'data' has {len(parts)} values, expected {n}")
    if _HEX_LIST.match(raw):
        return np.array([int(p, 16) for p in parts], dtype=np.int64)  # int() ignores the whitespace
    out = np.empty(n, np.int64)
    for k, p in enumerate(parts):
        p = p.strip(" \t\r\n")
        if not _HEX.match(p):
            raise FrameError(f"{where}: field 'data' {_value_name(k, 3)}: bad hex value {_short(p)} "
                             f"(expected 1 to 4 hex digits 0-9, A-F)")
        out[k] = int(p, 16)
    return out


def _int_counts(vals: list, where: str) -> np.ndarray:
    """``integer``: (n,) ints in 0..65535 (never bool, float or string) -> int64."""
    if set(map(type, vals)) == {int}:  # the usual frame: one vectorised range check
        try:
            arr = np.array(vals, dtype=np.int64)
        except OverflowError:  # beyond int64: the loop below names the value
            arr = None
        if arr is not None and not ((arr < 0) | (arr > 0xFFFF)).any():
            return arr
    for k, v in enumerate(vals):
        if type(v) is not int:
            raise FrameError(f"{where}: field 'integer' {_value_name(k, 3)}: expected an integer count, "
                             f"got {_desc(v)}")
        if not 0 <= v <= 0xFFFF:
            raise FrameError(f"{where}: field 'integer' {_value_name(k, 3)}: {_short(v)} outside the 16-bit "
                             f"count range 0..65535")
    return np.array(vals, dtype=np.int64)


def parse_frame(text: str | bytes, *, n_taxels: int = N_TAXELS, sensor: str = "1",
                source: str = "xela frame") -> XelaFrame:
    """Parse a xela_server JSON frame (``strict=False``: raw newlines inside ``data`` are allowed).

    Returns sensor ``sensor``'s counts (n_taxels, 3) uint16. Raises only FrameError, naming
    ``source`` and the field (for arrays also the value index, taxel and axis), for: a message over
    :data:`MAX_FRAME_BYTES`, non-UTF-8 bytes, invalid or too deeply nested JSON, duplicate keys, a
    Welcome message, a missing or wrongly typed field (JSON ``true`` is not a number, ``"5"`` is not
    an integer), a wrong count, bad hex (1..4 ASCII hex digits per value), counts outside
    0..65535, ``data`` and ``integer`` disagreeing, non-finite forces, temperatures outside
    (0, 1000) K, a negative or fractional ``message`` counter, a negative or non-finite ``time``, or an
    empty ``model``.
    """
    if type(n_taxels) is not int or n_taxels < 1:
        raise ValueError(f"n_taxels must be a positive int, got {n_taxels!r}")
    sensor = str(sensor)
    doc = _load(text, source)
    if not isinstance(doc, dict):
        raise FrameError(f"{source}: top level must be an object, got {_tname(doc)}")
    if doc.get("message") == "Welcome":
        raise FrameError(f"{source}: a Welcome message, not a data frame")
    msg, top_time = _check_top(doc, source)
    if sensor not in doc:
        raise FrameError(f"{source}: no sensor object '{sensor}'")
    s = doc[sensor]
    if type(s) is not dict:
        raise FrameError(f"{source}: sensor '{sensor}' must be an object, got {_tname(s)}")
    where = f"{source}: sensor '{sensor}'"
    if "model" not in s:
        raise FrameError(f"{where}: field 'model' is missing")
    model = _str(s["model"], where, "model")
    if not model or len(model) > MAX_MODEL_CHARS or not (model.isascii() and model.isprintable()):
        raise FrameError(f"{where}: field 'model' must be a non-empty printable ASCII name of at most "
                         f"{MAX_MODEL_CHARS} characters, got {_short(model)}")
    if "sensor" in s:
        sid = s["sensor"]
        if type(sid) not in (str, int) or str(sid) != sensor:
            raise FrameError(f"{where}: field 'sensor' = {_short(sid)} does not match its key '{sensor}'")
    if "taxels" in s:
        tx = s["taxels"]
        if type(tx) is not int:
            raise FrameError(f"{where}: field 'taxels' must be an integer, got {_desc(tx)}")
        if tx != n_taxels:
            raise FrameError(f"{where}: field 'taxels' = {_short(tx)}, expected {n_taxels}")
    for key in ("handedness",):
        if key in s:
            _str(s[key], where, key)
    n = n_taxels * 3
    ints = _hex_counts(s["data"], n, where) if "data" in s else None
    if "integer" in s:
        arr = _int_counts(_list(s, "integer", n, where), where)
        if ints is not None and not np.array_equal(arr, ints):
            k = int(np.flatnonzero(arr != ints)[0])
            raise FrameError(f"{where}: 'data' and 'integer' disagree at {_value_name(k, 3)} "
                             f"({ints[k]:04X} vs {arr[k]})")
        ints = arr
    if ints is None:
        raise FrameError(f"{where}: neither 'data' nor 'integer' present")
    forces = temp = None
    if "calibrated" in s:
        forces = _float_array(s, "calibrated", n_taxels, 3, where).reshape(n_taxels, 3)
    if "temp" in s:
        temp = _float_array(s, "temp", n_taxels, 1, where, bounds=TEMP_RANGE_K, unit=" K")
    if "ups" in s:
        _float_array(s, "ups", n_taxels, 1, where)
    if "time" in s:
        t = _real(s["time"], where, "time", lo=0.0)
    elif top_time is not None:
        t = top_time
    else:
        raise FrameError(f"{source}: field 'time' is missing (neither the frame nor sensor '{sensor}' has one)")
    return XelaFrame(message=msg, time_s=t, model=model, counts=ints.reshape(n_taxels, 3).astype(np.uint16),
                     forces_N=forces, temp_K=temp, sensor=sensor)


def serialize_frame(counts: np.ndarray, *, message: int = 0, time_s: float | None = None,
                    model: str = "XR23AHRCPP", forces_N: np.ndarray | None = None,
                    temp_K: np.ndarray | None = None, version: str = "twin-sim") -> str:
    """A xela_server frame for ``counts`` (368, 3) uint16 in server order (and optional forces, temps)."""
    counts = np.asarray(counts)
    if counts.ndim != 2 or counts.shape[1] != 3:
        raise ValueError(f"counts must be (n, 3), got {counts.shape}")
    flat = counts.reshape(-1).astype(np.int64)
    if flat.min() < 0 or flat.max() > 0xFFFF:
        raise ValueError("counts outside 0..65535")
    t = _time.time() if time_s is None else float(time_s)
    sensor = {
        "time": t, "sensor": "1", "model": model, "taxels": int(counts.shape[0]),
        "data": ",".join(f"{v:04X}" for v in flat), "integer": [int(v) for v in flat],
    }
    if forces_N is not None:
        sensor["calibrated"] = [round(float(v), 6) for v in np.asarray(forces_N).reshape(-1)]
    if temp_K is not None:
        sensor["temp"] = [round(float(v), 3) for v in np.asarray(temp_K).reshape(-1)]
    doc = {"message": int(message), "time": t, "sensors": 1, "type": "routine", "version": version, "1": sensor}
    return json.dumps(doc, separators=(",", ":"))
