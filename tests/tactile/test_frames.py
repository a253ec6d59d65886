"""xela_server frames: one parser for real and sim; malformed frames raise FrameError."""
from __future__ import annotations

import json

import numpy as np
import pytest

from twin.tactile.sensor import TactileSample
from twin.tactile.transducer import Transducer
from twin.tactile.xela import FrameError, parse_frame, serialize_frame


@pytest.mark.parametrize("name", ["XR23AHRCPP_frame.json", "XR23AHLCPP_frame.json"])
def test_real_frame_parses_to_its_integers(real_dir, name):
    text = (real_dir / name).read_text()
    fr = parse_frame(text, source=name)
    doc = json.loads(text, strict=False)
    want = np.array(doc["1"]["integer"]).reshape(368, 3)
    assert fr.counts.shape == (368, 3) and fr.counts.dtype == np.uint16
    np.testing.assert_array_equal(fr.counts, want)
    assert fr.temp_K is not None and 280 < fr.temp_K.mean() < 320


def _real(real_dir):
    return json.loads((real_dir / "XR23AHRCPP_frame.json").read_text(), strict=False)


def test_wrong_count_raises(real_dir):
    doc = _real(real_dir)
    doc["1"]["integer"] = doc["1"]["integer"][:-3]
    doc["1"]["data"] = ",".join(doc["1"]["data"].split(",")[:-3])
    with pytest.raises(FrameError, match="1101 values, expected 1104"):
        parse_frame(json.dumps(doc), source="short.json")


def test_bad_hex_raises(real_dir):
    doc = _real(real_dir)
    parts = doc["1"]["data"].split(",")
    parts[5] = "ZZ12"
    doc["1"]["data"] = ",".join(parts)
    with pytest.raises(FrameError, match="bad hex"):
        parse_frame(json.dumps(doc), source="hex.json")


def test_truncated_json_raises(real_dir):
    text = (real_dir / "XR23AHRCPP_frame.json").read_text()
    with pytest.raises(FrameError, match="trunc.json: not valid JSON"):
        parse_frame(text[: len(text) // 2], source="trunc.json")


def test_wrong_taxel_count_and_disagreement_raise(real_dir):
    doc = _real(real_dir)
    doc["1"]["taxels"] = 352
    with pytest.raises(FrameError, match="taxels"):
        parse_frame(json.dumps(doc))
    doc = _real(real_dir)
    doc["1"]["integer"][7] += 1
    with pytest.raises(FrameError, match="disagree"):
        parse_frame(json.dumps(doc))


def test_sim_sample_roundtrips_through_the_same_parser(hand):
    tr = Transducer.from_params(spec=hand, seed=0)
    f = np.zeros((368, 3))
    f[100:116, 2] = 0.4
    counts = tr.forward(f, 1.5)
    s = TactileSample(time_s=1.5, counts=counts, forces_N=tr.to_newtons(counts), message=42)
    text = s.to_json()
    doc = json.loads(text)
    assert doc["1"]["model"] == "XR23AHRCPP" and doc["1"]["taxels"] == 368 and doc["message"] == 42
    assert doc["1"]["data"].split(",")[0] == f"{counts[0, 0]:04X}"
    assert len(doc["1"]["temp"]) == 368
    back = TactileSample.from_frame(text)
    np.testing.assert_array_equal(back.counts, counts)
    np.testing.assert_allclose(back.forces_N, s.forces_N, atol=1e-6)
    assert back.time_s == 1.5 and back.message == 42
    # a real frame without 'calibrated' gets N from the transducer
    raw = serialize_frame(counts)
    np.testing.assert_allclose(TactileSample.from_frame(raw, tr).forces_N, tr.to_newtons(counts))


# ----------------------------------------------------------------------------- one FrameError per bad input
class _Doc:
    """Edit the parsed real frame in place (``fn(doc)``), then ``json.dumps`` it."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, text: str) -> str:
        doc = json.loads(text, strict=False)
        self.fn(doc)
        return json.dumps(doc)


def _edit(path: tuple, value) -> _Doc:
    """Set ``doc[path[0]][path[1]]... = value``."""
    def f(doc):
        o = doc
        for p in path[:-1]:
            o = o[p]
        o[path[-1]] = value
    return _Doc(f)


def _hex(k: int, value: str) -> _Doc:
    """Replace value ``k`` of the ``data`` hex string."""
    def f(doc):
        parts = doc["1"]["data"].split(",")
        parts[k] = value
        doc["1"]["data"] = ",".join(parts)
    return _Doc(f)


def _text_sub(old: str, new: str):
    """Replace the first ``old`` in the real frame's text (keeps its raw newlines)."""
    assert old
    return lambda text: text.replace(old, new, 1)


# (id, the bad input or a function of the real frame's text, expected message)
BAD_FRAMES = [
    ("deep brackets", "[" * 100000, r"^t: not valid JSON for a frame: nesting depth 100000 exceeds 16$"),
    ("deep objects", '{"a":' * 5000, r"nesting depth 5000"),
    ("taxels null", '{"message":1,"time":1,"1":{"model":"XR23AHRCPP","taxels":null}}',
     r"sensor '1': field 'taxels' must be an integer, got null"),
    ("sensor null", '{"message":1,"time":1,"1":null}', r"sensor '1' must be an object, got null"),
    ("top-level list", "[1, 2]", r"top level must be an object, got list"),
    ("temp string", _edit(("1", "temp", 3), "x"), r"field 'temp' value 3 \(taxel 3\): expected a number, got string 'x'"),
    ("taxels 1e999", _text_sub('"taxels":368', '"taxels":1e999'), r"field 'taxels' must be an integer, got float inf"),
    ("message 1e999", _text_sub('"message":2987', '"message":1e999'), r"field 'message' must be an integer, got float inf"),
    ("time 1e999", _text_sub('"time":1.7700191059914515E9', '"time":1e999'), r"t: field 'time' is not finite"),
    ("sensor time NaN", _text_sub('"time":1.7700191059914358E9', '"time":NaN'),
     r"sensor '1': field 'time' is not finite"),
    ("hex 16 digits", _hex(0, "FFFFFFFFFFFFFFFF"), r"field 'data' value 0 \(taxel 0 x\): bad hex value 'FFFFFFFFFFFFFFFF'"),
    ("integer 2**64", _edit(("1", "integer", 5), 2**64),
     r"field 'integer' value 5 \(taxel 1 z\): 18446744073709551616 outside the 16-bit count range"),
    ("integer 65536", _edit(("1", "integer", 40), 65536), r"value 40 \(taxel 13 y\): 65536 outside the 16-bit"),
    ("integer -1", _edit(("1", "integer", 0), -1), r"value 0 \(taxel 0 x\): -1 outside the 16-bit"),
    ("integer float", _edit(("1", "integer", 36), 32768.9), r"value 36 \(taxel 12 x\): expected an integer count, got float"),
    ("integer string", _edit(("1", "integer", 38), "32768"),
     r"value 38 \(taxel 12 z\): expected an integer count, got string '32768'"),
    ("integer true", _edit(("1", "integer", 2), True), r"value 2 \(taxel 0 z\): expected an integer count, got true"),
    ("integer null", _edit(("1", "integer"), None), r"field 'integer' must be a list, got null"),
    ("temp NaN", _edit(("1", "temp", 7), float("nan")), r"field 'temp' value 7 \(taxel 7\): nan is not finite"),
    ("temp Infinity", _edit(("1", "temp", 7), float("inf")), r"field 'temp' value 7 \(taxel 7\): inf is not finite"),
    ("temp negative K", _edit(("1", "temp", 9), -3.0), r"field 'temp' value 9 \(taxel 9\): -3.0 is outside \(0, 1000\) K"),
    ("temp true", _edit(("1", "temp", 0), True), r"field 'temp' value 0 \(taxel 0\): expected a number, got true"),
    ("ups string", _edit(("1", "ups", 4), "2.45"), r"field 'ups' value 4 \(taxel 4\): expected a number"),
    ("calibrated NaN", _edit(("1", "calibrated"), [0.0] * 1103 + [float("nan")]),
     r"field 'calibrated' value 1103 \(taxel 367 z\): nan is not finite"),
    ("message -1", _edit(("message",), -1), r"^t: field 'message' = -1 outside 0\.\."),
    ("message 1.5", _edit(("message",), 1.5), r"field 'message' must be an integer, got float 1.5"),
    ("message true", _edit(("message",), True), r"field 'message' must be an integer, got true"),
    ("message missing", _Doc(lambda d: d.pop("message")), r"field 'message' \(frame counter\) is missing"),
    ("time string", _edit(("time",), "123"), r"^t: field 'time' must be a number, got string '123'"),
    ("time -1", _edit(("time",), -1), r"^t: field 'time' = -1 must be >= 0"),
    ("sensor time -1", _edit(("1", "time"), -1.0), r"sensor '1': field 'time' = -1.0 must be >= 0"),
    ("no time at all", _Doc(lambda d: (d.pop("time"), d["1"].pop("time"))), r"field 'time' is missing"),
    ("model 0", _edit(("1", "model"), 0), r"sensor '1': field 'model' must be a string, got int 0"),
    ("model empty", _edit(("1", "model"), ""), r"field 'model' must be a non-empty printable ASCII name"),
    ("model missing", _Doc(lambda d: d["1"].pop("model")), r"field 'model' is missing"),
    ("hex plus sign", _hex(3, "+805"), r"field 'data' value 3 \(taxel 1 x\): bad hex value '\+805'"),
    ("hex underscore", _hex(4, "8_05"), r"value 4 \(taxel 1 y\): bad hex value '8_05'"),
    ("hex arabic digit", _hex(5, "\u0668056"), r"value 5 \(taxel 1 z\): bad hex value"),
    ("hex fullwidth", _hex(6, "\uff18\uff10\uff15\uff16"), r"value 6 \(taxel 2 x\): bad hex value"),
    ("hex 0x prefix", _hex(7, "0x80"), r"value 7 \(taxel 2 y\): bad hex value '0x80'"),
    ("hex empty", _hex(8, ""), r"value 8 \(taxel 2 z\): bad hex value ''"),
    ("taxels true", _edit(("1", "taxels"), True), r"field 'taxels' must be an integer, got true"),
    ("taxels string", _edit(("1", "taxels"), "368"), r"field 'taxels' must be an integer, got string '368'"),
    ("sensors 0", _edit(("sensors",), 0), r"field 'sensors' = 0 outside 1\.\.65535"),
    ("version number", _edit(("version",), 1.8), r"field 'version' must be a string, got float 1.8"),
    ("sensor id mismatch", _edit(("1", "sensor"), "2"), r"field 'sensor' = '2' does not match its key '1'"),
    ("huge integer literal", _text_sub('"message":2987', '"message":' + "9" * 5000),
     r"a number literal of 5000 digits"),
    ("duplicate key", _text_sub('"sensors":1', '"sensors":1,"sensors":2'), r"key 'sensors' appears twice"),
    ("over 1 MiB", lambda text: text + " " * (1 << 20), r"exceeds the 1048576"),
    ("not UTF-8", lambda text: text.encode()[:40] + b"\xff" + text.encode()[41:], r"not UTF-8 text \(byte 40"),
    ("welcome", '{"message":"Welcome","time":1.0}', r"a Welcome message"),
    ("empty", "", r"not valid JSON"),
]


@pytest.mark.parametrize("case", BAD_FRAMES, ids=[c[0] for c in BAD_FRAMES])
def test_each_bad_input_gives_one_frame_error(real_dir, case):
    _, make, want = case
    text = (real_dir / "XR23AHRCPP_frame.json").read_text()
    made = make(text) if callable(make) else make
    assert made != text
    with pytest.raises(FrameError, match=want) as ei:
        parse_frame(made, source="t")
    assert type(ei.value) is FrameError and str(ei.value).startswith("t: ")


@pytest.mark.parametrize("name", ["XR23AHRCPP_frame.json", "XR23AHLCPP_frame.json"])
def test_real_frames_parse_as_bytes_and_str_alike(real_dir, name):
    raw = (real_dir / name).read_bytes()
    a, b = parse_frame(raw), parse_frame(raw.decode())
    np.testing.assert_array_equal(a.counts, b.counts)
    assert a.model == name.split("_")[0] and a.message == b.message and a.time_s == b.time_s
