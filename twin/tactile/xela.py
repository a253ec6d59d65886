"""xela_server WebSocket JSON frames: one parser and one serialiser for sim and real.

A frame (facts §3) has top-level ``message`` (counter), ``time`` (epoch s), ``sensors``,
``type``, ``version`` and one object per sensor keyed ``"1"``, ``"2"``, ... Each sensor
object carries ``model``, ``taxels``, ``data`` (comma-separated 4-hex-digit values, x,y,z per
taxel; real servers put raw newlines inside it), ``integer`` (the same values as ints),
optionally ``calibrated`` (N), ``temp`` (K).
"""
from __future__ import annotations

import json
import math
import time as _time
from dataclasses import dataclass

import numpy as np

N_TAXELS = 368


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


def _values(obj: dict, key: str, n: int, source: str) -> list:
    vals = obj[key]
    if not isinstance(vals, list):
        raise FrameError(f"{source}: field '{key}' must be a list, got {type(vals).__name__}")
    if len(vals) != n:
        raise FrameError(f"{source}: field '{key}' has {len(vals)} values, expected {n}")
    return vals


def parse_frame(text: str | bytes, *, n_taxels: int = N_TAXELS, sensor: str = "1",
                source: str = "xela frame") -> XelaFrame:
    """Parse a xela_server JSON frame (``strict=False``: raw newlines inside ``data`` are allowed).

    Raises FrameError naming ``source`` and the field on truncated JSON, a wrong count, bad hex,
    values outside 0..65535, or ``data`` and ``integer`` disagreeing.
    """
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    try:
        doc = json.loads(text, strict=False)
    except json.JSONDecodeError as exc:
        raise FrameError(f"{source}: not valid JSON ({exc.msg} at char {exc.pos})") from exc
    if not isinstance(doc, dict):
        raise FrameError(f"{source}: top level must be an object")
    if doc.get("message") == "Welcome":
        raise FrameError(f"{source}: a Welcome message, not a data frame")
    if sensor not in doc or not isinstance(doc[sensor], dict):
        raise FrameError(f"{source}: no sensor object '{sensor}'")
    s = doc[sensor]
    where = f"{source}: sensor '{sensor}'"
    if "taxels" in s and int(s["taxels"]) != n_taxels:
        raise FrameError(f"{where}: field 'taxels' = {s['taxels']}, expected {n_taxels}")
    n = n_taxels * 3
    ints = None
    if "data" in s:
        raw = s["data"]
        if not isinstance(raw, str):
            raise FrameError(f"{where}: field 'data' must be a hex string")
        parts = [p.strip() for p in raw.replace("\n", "").replace("\r", "").split(",")]
        parts = [p for p in parts if p]
        if len(parts) != n:
            raise FrameError(f"{where}: field 'data' has {len(parts)} values, expected {n}")
        try:
            ints = np.array([int(p, 16) for p in parts], dtype=np.int64)
        except ValueError as exc:
            raise FrameError(f"{where}: field 'data' has a bad hex value ({exc})") from exc
    if "integer" in s:
        vals = _values(s, "integer", n, where)
        try:
            arr = np.array(vals, dtype=np.int64)
        except (TypeError, ValueError) as exc:
            raise FrameError(f"{where}: field 'integer' has a non-integer value") from exc
        if ints is not None and not np.array_equal(arr, ints):
            k = int(np.flatnonzero(arr != ints)[0])
            raise FrameError(f"{where}: 'data' and 'integer' disagree at value {k}")
        ints = arr
    if ints is None:
        raise FrameError(f"{where}: neither 'data' nor 'integer' present")
    if ints.min() < 0 or ints.max() > 0xFFFF:
        raise FrameError(f"{where}: counts outside the 16-bit range")
    forces = temp = None
    if "calibrated" in s:
        forces = np.array(_values(s, "calibrated", n, where), dtype=np.float64).reshape(n_taxels, 3)
        if not np.isfinite(forces).all():
            raise FrameError(f"{where}: field 'calibrated' has NaN/inf")
    if "temp" in s:
        temp = np.array(_values(s, "temp", n_taxels, where), dtype=np.float64)
    try:
        msg = int(doc.get("message", 0))
        t = float(s.get("time", doc.get("time", 0.0)))
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{source}: field 'message'/'time' is not a number") from exc
    if not math.isfinite(t):
        raise FrameError(f"{source}: field 'time' is not finite")
    return XelaFrame(message=msg, time_s=t, model=str(s.get("model", "")),
                     counts=ints.reshape(n_taxels, 3).astype(np.uint16), forces_N=forces, temp_K=temp, sensor=sensor)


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
