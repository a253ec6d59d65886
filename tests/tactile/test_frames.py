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
