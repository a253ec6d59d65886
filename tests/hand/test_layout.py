"""Taxel layout, token map and converters against the real data in the reference data folder ($TWIN_SHARED/real)."""
from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh

from twin.hand import HandSpecError, load_hand, load_layout, load_tokens


def _collision_meshes(urdf: Path) -> dict[str, list]:
    out = {}
    for link in ET.parse(urdf).getroot().findall("link"):
        meshes = []
        for col in link.findall("collision"):
            o = col.find("origin")
            xyz = np.array([float(v) for v in o.get("xyz").split()]) if o is not None else np.zeros(3)
            g = col.find("geometry")[0]
            if g.tag == "box":
                m = trimesh.creation.box(extents=[float(v) for v in g.get("size").split()])
            elif g.tag == "mesh":
                m = trimesh.load(urdf.parent / g.get("filename"), force="mesh").convex_hull
            else:
                raise AssertionError(g.tag)
            m.apply_translation(xyz)
            meshes.append(m)
        out[link.get("name")] = meshes
    return out


def test_counts(hand):
    lay = hand.layout
    assert len(lay.module_id) == 368 and hand.layout.pos_m.shape == (368, 3)
    types = {m: str(lay.module_type[lay.module_indices[m][0]]) for m in lay.modules}
    assert sorted(types.values()).count("uSPa44") == 11
    assert sorted(types.values()).count("uSCuAH") == 4
    assert sorted(types.values()).count("uSPa46") == 3
    assert hand.tokens.index.shape == (19, 16)
    assert hand.token_flat(np.zeros((368, 3))).shape == (912,)


def test_every_taxel_on_its_link_surface_with_outward_normal(hand):
    meshes = _collision_meshes(hand.urdf_path)
    lay = hand.layout
    for i in range(368):
        ms = meshes[lay.link[i]]
        p, n = lay.pos_m[i], lay.normal[i]
        d = min(abs(float(trimesh.proximity.signed_distance(m, [p])[0])) for m in ms)
        assert d <= 5e-4, f"taxel {i} ({lay.module_id[i]}/{lay.taxel[i]}) is {d * 1000:.2f} mm off {lay.link[i]}"
        assert not any(m.contains([p + 1e-3 * n])[0] for m in ms), f"taxel {i}: normal points inward"
        assert any(m.contains([p - 1e-3 * n])[0] for m in ms), f"taxel {i}: not backed by the link"


def test_taxel_spacing_at_least_0p8_pitch(hand):
    lay = hand.layout
    pitch = {"uSPa44": 0.0046666, "uSPa46": 0.00717, "uSCuAH": 0.0059}
    for m, idx in lay.module_indices.items():
        p = lay.pos_m[idx]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(idx))
        assert d.min() >= 0.8 * pitch[str(lay.module_type[idx[0]])] - 1e-9, m


def test_server_order_matches_joint_map(hand, real_dir):
    names = {}
    for line in (real_dir / "server_model_joint_map.yaml").read_text().splitlines():
        if ":" in line and line.strip()[0].isdigit():
            k, v = line.split(":", 1)
            names[int(k)] = v.strip()
    assert len(names) == 368
    for i in range(368):
        _, _, _, mid, model, taxel, _ = names[i].split("_")
        assert hand.layout.module_id[i] == mid and hand.layout.taxel[i] == int(taxel), i


def test_real_frame_round_trips(hand, real_dir):
    doc = json.loads((real_dir / "XR23AHRCPP_frame.json").read_text(), strict=False)
    ints = np.array(doc["1"]["integer"], dtype=np.uint16)
    tax = hand.taxels_from_flat(ints)
    assert tax.shape == (368, 3)
    np.testing.assert_array_equal(hand.flat_from_taxels(tax), ints)
    tok = hand.token_view(tax)
    assert tok.shape == (19, 48)
    back = hand.taxels_from_tokens(tok)
    covered = np.unique(hand.tokens.index)
    np.testing.assert_array_equal(back[covered], tax[covered])
    np.testing.assert_array_equal(hand.tokens_from_flat(hand.token_flat(tax)), tok)
    assert hand.module_view(tax, "51").shape == (4, 6, 3)
    assert hand.module_view(tax, "13").shape == (30, 3)
    np.testing.assert_array_equal(hand.module_view(tax, "10")[0, 0], tax[hand.layout.module_indices["10"][0]])


def test_tokens_cover_modules_and_palm_overlap(hand):
    tm = hand.tokens
    assert tm.module_ids.count("53") == 2  # one palm module feeds two overlapping tokens
    a, b = (tm.index[k] for k in range(19) if tm.module_ids[k] == "53")
    assert len(set(a) & set(b)) == 8 and len(set(a) | set(b)) == 24
    for k in range(19):
        assert set(hand.layout.module_id[tm.index[k]]) == {tm.module_ids[k]}


def test_dead_module_mask():
    h = load_hand(dead_modules=("32",))
    tok = h.token_view(np.ones((368, 3)))
    k = h.tokens.module_ids.index("32")
    assert not h.tokens.alive[k] and tok[k].sum() == 0 and tok.sum() == 18 * 48


def test_r2c_palm_layout_selectable():
    h = load_hand(layout="r2c")
    d = load_hand()
    idx = h.layout.module_indices["51"]
    assert not np.allclose(h.layout.pos_m[idx], d.layout.pos_m[d.layout.module_indices["51"]])


def _copy_layout(tmp_path: Path, hand) -> Path:
    dst = tmp_path / "layout.csv"
    shutil.copy(hand.layout.source, dst)
    return dst


def test_malformed_layout_unknown_link(tmp_path, hand):
    p = _copy_layout(tmp_path, hand)
    p.write_text(p.read_text().replace(",link_2.0,", ",link_99.0,", 1))
    with pytest.raises(HandSpecError, match=r"layout.csv: taxel row \d+: link 'link_99.0'"):
        load_layout(p, set(hand.links))


def test_malformed_layout_duplicate_index(tmp_path, hand):
    p = _copy_layout(tmp_path, hand)
    lines = p.read_text().splitlines()
    data_start = next(i for i, l in enumerate(lines) if l.startswith("server_index"))
    lines[data_start + 2] = "0" + lines[data_start + 2][lines[data_start + 2].index(","):]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(HandSpecError, match="duplicate server_index 0"):
        load_layout(p)


def test_malformed_layout_wrong_count(tmp_path, hand):
    p = _copy_layout(tmp_path, hand)
    p.write_text("\n".join(p.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(HandSpecError, match="expected 368 taxel rows, found 367"):
        load_layout(p)


def test_malformed_urdf(tmp_path, hand):
    bad = tmp_path / "bad.urdf"
    bad.write_text(hand.urdf_path.read_text().replace('<child link="link_5.0"/>', '<child link="link_55.0"/>'))
    with pytest.raises(HandSpecError, match=r"bad.urdf: joint 'joint_5.0': child link 'link_55.0'"):
        load_hand(urdf_path=bad)
    trunc = tmp_path / "trunc.urdf"
    trunc.write_text(hand.urdf_path.read_text()[:5000])
    with pytest.raises(HandSpecError, match="trunc.urdf: cannot parse URDF"):
        load_hand(urdf_path=trunc)


def test_malformed_tokens(tmp_path, hand):
    p = tmp_path / "tok.toml"
    p.write_text(hand.tokens.source.read_text().replace("[[token]]", "[[tokenx]]", 1))
    with pytest.raises(HandSpecError, match="tok.toml: expected 19"):
        load_tokens(p)


def test_generated_files_are_up_to_date(tmp_path, shared, hand):
    from twin.hand.build import build

    build(shared, tmp_path)
    for name in ("allegro_right.urdf", "allegro_right_lift2p5mm.urdf", "allegro_left.urdf", "uskin_layout.csv",
                 "uskin_layout_r2c.csv", "uskin_layout_left.csv", "uskin_tokens.toml"):
        assert (tmp_path / name).read_text() == (hand.urdf_path.parent / name).read_text(), name
