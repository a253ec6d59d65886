"""Object files: every shipped object loads; malformed files fail with one clear error."""
from __future__ import annotations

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
