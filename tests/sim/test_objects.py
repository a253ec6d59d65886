"""Object files: every shipped object loads; malformed files fail with one clear error."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from twin.sim.objects import ObjectSpecError, list_objects, load_object_spec

PAPER_OBJECTS = {"corrugated_box": ("trained", True, False), "pet_bottle_bag": ("trained", True, True),
                 "stuffed_apple": ("trained", False, False), "sponge": ("trained", False, True),
                 "bottle_can": ("untrained", True, False), "long_sponge": ("untrained", True, True),
                 "stuffed_dice": ("untrained", False, False), "large_ball": ("untrained", False, True),
                 "slipper": ("irregular", True, False), "cup": ("irregular", False, False),
                 "stuffed_animal": ("irregular", False, True), "duck_figure": ("irregular", False, False)}


def test_the_twelve_objects():
    assert set(list_objects()) == set(PAPER_OBJECTS)
    for name, (cat, long, soft) in PAPER_OBJECTS.items():
        s = load_object_spec(name)
        assert (s.category, s.long, s.soft) == (cat, long, soft)
        assert 0.005 < s.mass_kg < 0.5 and s.friction > 0
        mesh = s.visual_mesh()
        assert mesh.is_watertight or s.shape == "compound"
        ext = mesh.bounds[1] - mesh.bounds[0]
        assert np.all(ext < 0.3) and np.all(ext > 0.01)
        if soft:
            faces = s.render_faces()
            n = len(s.tet_mesh().nodes)
            assert faces.ndim == 2 and faces.shape[1] == 3 and faces.max() < n
            assert s.tet_mesh().volume_m3() > 0


GOOD = """name = "x"\ncategory = "trained"\nlong = false\nsoft = false\nshape = "box"
size_m = [0.1, 0.05, 0.05]\nmass_kg = 0.1\nfriction = 0.5\n"""


@pytest.mark.parametrize("edit, field", [
    (lambda t: t.replace('mass_kg = 0.1\n', ''), "mass_kg"),
    (lambda t: t.replace('mass_kg = 0.1', 'mass_kg = -0.1'), "mass_kg"),
    (lambda t: t.replace('shape = "box"', 'shape = "torus"'), "shape"),
    (lambda t: t.replace('size_m = [0.1, 0.05, 0.05]', 'size_m = [0.1, 0.05]'), "size_m"),
    (lambda t: t + "colour = 'red'\n", "colour"),
    (lambda t: t.replace('soft = false', 'soft = true'), "soft_params"),
])
def test_malformed_file_fails_clearly(tmp_path: Path, edit, field):
    path = tmp_path / "bad.toml"
    path.write_text(edit(GOOD))
    with pytest.raises(ObjectSpecError) as exc:
        load_object_spec(path)
    msg = str(exc.value)
    assert str(path) in msg and field in msg
    assert isinstance(exc.value, ValueError)


def test_good_file_loads(tmp_path: Path):
    path = tmp_path / "ok.toml"
    path.write_text(GOOD)
    assert load_object_spec(path).mass_kg == 0.1


def test_unknown_name():
    with pytest.raises(ObjectSpecError, match="not found"):
        load_object_spec("no_such_object")


SOFT = GOOD.replace("soft = false", "soft = true") + "[soft_params]\ngrid = [4, 3, 3]\n"
COMPOUND = GOOD.replace('shape = "box"', 'shape = "compound"') + \
    '[[parts]]\nshape = "sphere"\nsize_m = [0.05, 0.05, 0.05]\npos_m = [0.0, 0.0, 0.0]\n'


def _sub(base: str, old: str, new: str) -> str:
    assert old in base
    return base.replace(old, new, 1)


# (id, file text, the message after "<path>": one error naming the field)
BAD_OBJECTS = [
    ("invalid TOML", GOOD + "mass_kg = \n", r": invalid TOML: Invalid value \(at line 9"),
    ("key twice", GOOD + "mass_kg = 0.2\n", r": invalid TOML: Cannot overwrite a value"),
    ("mass as a string", _sub(GOOD, "mass_kg = 0.1", 'mass_kg = "0.1"'), r"\.mass_kg: expected a number, got '0\.1'"),
    ("mass as a bool", _sub(GOOD, "mass_kg = 0.1", "mass_kg = true"), r"\.mass_kg: expected a number, got True"),
    ("mass NaN", _sub(GOOD, "mass_kg = 0.1", "mass_kg = nan"), r"\.mass_kg: must be finite, got nan"),
    ("mass inf", _sub(GOOD, "mass_kg = 0.1", "mass_kg = inf"), r"\.mass_kg: must be finite, got inf"),
    ("mass in grams", _sub(GOOD, "mass_kg = 0.1", "mass_kg = 100.0"), r": mass_kg: must be > 0 and <= 20 kg, got 100"),
    ("size element a string", _sub(GOOD, "[0.1, 0.05, 0.05]", '[0.1, "a", 0.05]'), r"\.size_m\[1\]: expected a number"),
    ("size zero", _sub(GOOD, "[0.1, 0.05, 0.05]", "[0.1, 0, 0.05]"), r": size_m: sizes must be > 0 and <= 1\.0 m"),
    ("size in mm", _sub(GOOD, "[0.1, 0.05, 0.05]", "[100.0, 50.0, 50.0]"), r": size_m: sizes must be > 0 and <= 1\.0 m"),
    ("size a table", _sub(GOOD, "[0.1, 0.05, 0.05]", "{a = 1}"), r"\.size_m: expected an array, got dict"),
    ("friction huge", _sub(GOOD, "friction = 0.5", "friction = 1e9"), r": friction: must be >= 0 and <= 10"),
    ("spinning friction negative", GOOD + "spinning_friction = -1.0\n", r": spinning_friction: must be >= 0"),
    ("rolling friction NaN", GOOD + "rolling_friction = nan\n", r"\.rolling_friction: must be finite"),
    ("axis y", GOOD + 'axis = "y"\n', r": axis: must be 'x' or 'z', got 'y'"),
    ("unknown category", _sub(GOOD, '"trained"', '"other"'), r": category: unknown category 'other'"),
    ("empty name", _sub(GOOD, 'name = "x"', 'name = ""'), r": name: must not be empty"),
    ("name a number", _sub(GOOD, 'name = "x"', "name = 3"), r"\.name: expected a string, got 3"),
    ("long a string", _sub(GOOD, "long = false", 'long = "no"'), r"\.long: expected true/false, got 'no'"),
    ("parts on a box", GOOD + '[[parts]]\nshape = "sphere"\nsize_m = [0.05, 0.05, 0.05]\n',
     r": parts: only a compound object has \[\[parts\]\] \(shape is 'box'\)"),
    ("part shape", _sub(COMPOUND, 'shape = "sphere"', 'shape = "torus"'), r"\.parts\[0\]: shape: unknown part shape"),
    ("part size", _sub(COMPOUND, "size_m = [0.05, 0.05, 0.05]", "size_m = [0.05]"),
     r"\.parts\[0\]\.size_m: expected 3 values, got 1"),
    ("part unknown key", COMPOUND + 'colour = "red"\n', r"\.parts\[0\]: unknown field\(s\) \['colour'\]"),
    ("part position NaN", _sub(COMPOUND, "pos_m = [0.0, 0.0, 0.0]", "pos_m = [nan, 0.0, 0.0]"),
     r"\.parts\[0\]\.pos_m\[0\]: must be finite"),
    ("part far away", _sub(COMPOUND, "pos_m = [0.0, 0.0, 0.0]", "pos_m = [5.0, 0.0, 0.0]"),
     r"\.parts\[0\]: pos_m: each coordinate must be within \+-1\.0 m"),
    ("soft grid too coarse", _sub(SOFT, "grid = [4, 3, 3]", "grid = [1, 3, 3]"), r"\.soft_params: grid: need 3 node"),
    ("soft grid too fine", _sub(SOFT, "grid = [4, 3, 3]", "grid = [1000, 1000, 1000]"),
     r"\.soft_params: grid: need 3 node counts in 2\.\.32"),
    ("soft grid float", _sub(SOFT, "grid = [4, 3, 3]", "grid = [4.5, 3, 3]"),
     r"\.soft_params\.grid\[0\]: expected an integer, got 4\.5"),
    ("soft mu zero", SOFT + "mu_Pa = 0.0\n", r"\.soft_params: mu_Pa: must be > 0"),
    ("soft compound", _sub(SOFT, 'shape = "box"', 'shape = "compound"'), r": parts: a compound object needs"),
    ("soft cylinder along z", _sub(SOFT, 'shape = "box"', 'shape = "cylinder"\naxis = "z"'),
     r": axis: a soft cylinder must have axis = 'x', got 'z'"),
    ("soft_params on a rigid object", GOOD + "[soft_params]\ngrid = [4, 3, 3]\n",
     r": soft_params: only a soft object \(soft = true\) takes"),
    ("source in the file", GOOD + 'source = "elsewhere.toml"\n', r": field 'source' is set by the loader"),
    ("notes a number", GOOD + "notes = 3\n", r"\.notes: expected a string, got 3"),
    ("byte-order mark", "\ufeff" + GOOD, r": invalid TOML: Invalid statement \(at line 1, column 1\)"),
]


@pytest.mark.parametrize("case", BAD_OBJECTS, ids=[c[0] for c in BAD_OBJECTS])
def test_each_bad_object_file_gives_one_error(tmp_path: Path, case):
    _, text, want = case
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ObjectSpecError, match=re.escape(str(path)) + want):
        load_object_spec(path)


def test_not_utf8_object_file(tmp_path: Path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(GOOD.replace('"x"', '"caf\xe9"').encode("latin-1"))
    with pytest.raises(ObjectSpecError, match=re.escape(str(path)) + r": not UTF-8 text \(byte \d+"):
        load_object_spec(path)


@pytest.mark.parametrize("text", [SOFT, COMPOUND, _sub(SOFT, 'shape = "box"', 'shape = "cylinder"')],
                         ids=["soft box", "compound", "soft cylinder along x"])
def test_the_good_variants_of_the_table_load(tmp_path: Path, text: str):
    path = tmp_path / "ok.toml"
    path.write_text(text)
    s = load_object_spec(path)
    assert s.source == str(path) and (s.soft_params is not None) == s.soft and bool(s.parts) == (s.shape == "compound")
