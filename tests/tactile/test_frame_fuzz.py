"""Property test of the xela frame parser: mutations of the two real frames raise only FrameError,
and whatever is accepted is a well-formed frame (uint16 counts in range, finite fields).

Profiles: ``ci`` (default, a few hundred examples per test, derandomised, well under 30 s),
``medium`` (``TWIN_FUZZ=medium``: 3000 per test, random, about a minute) and ``long``
(``TWIN_FUZZ=long``: 20000 examples per test, random). With ``-s`` the random profiles print how many frames were tried, accepted and rejected and the slowest parse::

    TWIN_FUZZ=long python -m pytest -q -s tests/tactile/test_frame_fuzz.py
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from twin.tactile.xela import MAX_COUNTER, N_TAXELS, TEMP_RANGE_K, FrameError, parse_frame  # noqa: E402

_COMMON = dict(deadline=None, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                      HealthCheck.filter_too_much])
settings.register_profile("ci", max_examples=400, derandomize=True, **_COMMON)
settings.register_profile("long", max_examples=20000, **_COMMON)
settings.register_profile("medium", max_examples=3000, **_COMMON)  # TWIN_FUZZ=medium: a quicker random run
PROFILE = os.environ.get("TWIN_FUZZ", "ci")
FUZZ = settings.get_profile(PROFILE)
PER_CASE_LIMIT_S = 2.0  # generous: a 1 MiB worst case parses in well under 0.1 s

NAMES = ("XR23AHRCPP", "XR23AHLCPP")
REAL: dict[str, str] = {}  # the real frames' text, filled from the ``real_dir`` fixture
PATHS: dict[str, list[tuple]] = {}

TOKENS = ["1e999", "-1e999", "NaN", "Infinity", "-Infinity", "null", "true", "false", "[" * 40, "[" * 20000,
          "{" * 3000, '{"a":' * 200, "]" * 10, '"', "\\", ",", ":", "0x10", "1.5", "-1", "9" * 60, "2e308", "{}",
          "[]", '"\\ud800"', "\u0668", "+", "_", "\x00", "\n", "\ufeff", "65536", "-0", "1E400"]
ODD_HEX = ["+805", "8_05", "\u0668056", "\uff18\uff10", "0x80", "FFFFF", "", " ", "80 56", "-1", "1e3", "ZZ"]

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.integers(-3, 70000)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8) | st.sampled_from(ODD_HEX),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6)

STATS = {"frames": 0, "accepted": 0, "rejected": 0, "max_s": 0.0, "other_exceptions": 0, "bad_accepted": 0}


@st.composite
def text_mutation(draw, text: str) -> str | bytes:
    """Byte flips, truncation, token insertion or deletion on the raw text."""
    if not text:
        return draw(st.sampled_from(TOKENS))
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "delete", "replace"]))
    if kind == "flip":
        b = bytearray(text.encode())
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= draw(st.integers(1, 255))
        return bytes(b)
    i = draw(st.integers(0, len(text)))
    if kind == "truncate":
        return text[:i]
    if kind == "delete":
        return text[:i] + text[i + draw(st.integers(1, 50)):]
    tok = draw(st.sampled_from(TOKENS) | st.text(max_size=6))
    j = i + (draw(st.integers(1, 12)) if kind == "replace" else 0)
    return text[:i] + tok + text[j:]


def _paths(doc: dict) -> list[tuple]:
    """Every field of the frame, and a few elements of each list / hex string, as key paths."""
    out: list[tuple] = [(k,) for k in doc]
    s = doc["1"]
    for k, v in s.items():
        out.append(("1", k))
        if isinstance(v, list):
            out += [("1", k, i) for i in (0, 1, 2, len(v) // 2, len(v) - 1)]
    return out


@pytest.fixture(scope="module", autouse=True)
def _real_frames(real_dir: Path):
    for n in NAMES:
        REAL[n] = (real_dir / f"{n}_frame.json").read_text()
        PATHS[n] = _paths(json.loads(REAL[n], strict=False))


@st.composite
def value_mutation(draw, name: str) -> str:
    """Replace one or more values of the parsed real frame with other JSON values or types."""
    doc = json.loads(REAL[name], strict=False)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS[name]))
        o = doc
        try:
            for p in path[:-1]:
                o = o[p]
            if path[-1] == "data" and draw(st.booleans()):  # one bad hex value inside the string
                parts = o["data"].split(",")
                parts[draw(st.integers(0, len(parts) - 1))] = draw(st.sampled_from(ODD_HEX) | st.text(max_size=5))
                o["data"] = ",".join(parts)
            elif draw(st.integers(0, 9)) == 0:
                o.pop(path[-1])  # a missing field
            else:
                o[path[-1]] = draw(json_values)
        except (KeyError, IndexError, TypeError, AttributeError):
            pass  # an earlier mutation removed or retyped the parent
    return json.dumps(doc, allow_nan=True)


@st.composite
def near_valid_mutation(draw, name: str) -> str:
    """Counts, counter, times and temperatures changed to numbers near their valid ranges, ``data``
    and ``integer`` kept consistent (or one of them dropped): many of these frames are accepted."""
    doc = json.loads(REAL[name], strict=False)
    s = doc["1"]
    ints = list(s["integer"])
    for _ in range(draw(st.integers(0, 4))):
        ints[draw(st.integers(0, len(ints) - 1))] = draw(st.integers(-3, 0x10002))
    s["integer"] = ints
    s["data"] = ",\n".join(f"{v:04X}" if v >= 0 else str(v) for v in ints)
    drop = draw(st.sampled_from([None, None, "data", "integer", "temp", "ups", "time"]))
    if drop:
        s.pop(drop)
    doc["message"] = draw(st.integers(-2, 2**64) | st.just(doc["message"]))
    doc["time"] = draw(st.floats(-1.0, 2e9, allow_nan=False) | st.just(doc["time"]))
    if "temp" in s and draw(st.booleans()):
        s["temp"][draw(st.integers(0, N_TAXELS - 1))] = draw(st.floats(-10.0, 1010.0, allow_nan=False))
    return json.dumps(doc)


@st.composite
def mutated_frame(draw) -> str | bytes:
    name = draw(st.sampled_from(NAMES))
    family = draw(st.integers(0, 3))
    if family == 0:
        return draw(value_mutation(name))
    if family == 1:
        return draw(near_valid_mutation(name))
    out: str | bytes = REAL[name]
    for _ in range(draw(st.integers(1, 3))):
        if isinstance(out, bytes):
            break
        out = draw(text_mutation(out))
    return out


def _check_parse(text: str | bytes) -> None:
    STATS["frames"] += 1
    t0 = time.perf_counter()
    try:
        fr = parse_frame(text, source="fuzz")
    except FrameError as exc:
        dt = time.perf_counter() - t0
        STATS["rejected"] += 1
        assert type(exc) is FrameError and str(exc).startswith("fuzz")
        assert len(str(exc)) < 400  # bounded message
    except Exception:
        STATS["other_exceptions"] += 1
        raise
    else:
        dt = time.perf_counter() - t0
        STATS["accepted"] += 1
        ok = (fr.counts.dtype == np.uint16 and fr.counts.shape == (N_TAXELS, 3)
              and type(fr.message) is int and 0 <= fr.message <= MAX_COUNTER
              and math.isfinite(fr.time_s) and fr.time_s >= 0 and isinstance(fr.model, str) and fr.model
              and (fr.forces_N is None or (fr.forces_N.shape == (N_TAXELS, 3) and np.isfinite(fr.forces_N).all()))
              and (fr.temp_K is None or (fr.temp_K.shape == (N_TAXELS,) and np.isfinite(fr.temp_K).all()
                                         and (fr.temp_K > TEMP_RANGE_K[0]).all() and (fr.temp_K < TEMP_RANGE_K[1]).all())))
        if not ok:
            STATS["bad_accepted"] += 1
        assert ok, f"accepted an out-of-range frame: {fr}"
    STATS["max_s"] = max(STATS["max_s"], dt)
    assert dt < PER_CASE_LIMIT_S, f"parse took {dt:.3f} s"


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    if PROFILE != "ci":
        print(f"\n[frame fuzz, profile {PROFILE}] frames={STATS['frames']} accepted={STATS['accepted']} "
              f"rejected={STATS['rejected']} other_exceptions={STATS['other_exceptions']} "
              f"bad_accepted={STATS['bad_accepted']} max_parse_ms={1e3 * STATS['max_s']:.2f}")


@FUZZ
@given(mutated_frame())
def test_mutated_real_frames_raise_only_frame_error(text):
    _check_parse(text)


@FUZZ
@given(st.sampled_from(NAMES), st.lists(st.sampled_from(TOKENS), min_size=1, max_size=4),
       st.floats(0, 1))
def test_tokens_spliced_into_values_raise_only_frame_error(name, tokens, where):
    """Tokens placed right after a ``:`` or ``,`` (where a JSON value starts), which keeps the JSON
    valid far more often than a random position does."""
    text = REAL[name]
    starts = [i + 1 for i, c in enumerate(text) if c in ":,"]
    i = starts[int(where * (len(starts) - 1))]
    _check_parse(text[:i] + "".join(tokens) + text[i:])


def test_unmutated_frames_are_accepted():
    for text in REAL.values():
        _check_parse(text)
    assert STATS["other_exceptions"] == 0 and STATS["bad_accepted"] == 0
