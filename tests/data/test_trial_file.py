"""Trial files: round trip, atomic writes, and one clear TrialError (file + field) for every kind of damage."""
from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest

from twin.data import TrialError, read_info, read_meta, read_trial, write_trial
from twin.data.synthetic import synthetic_trial
from twin.core.trial import SCHEMA, SCHEMA_VERSION, USERBLOCK


@pytest.fixture()
def written(tmp_path: Path) -> Path:
    return write_trial(synthetic_trial(30, seed=4, object="corrugated_box", orientation_deg=135.0), tmp_path / "t.h5")


def test_round_trip(written: Path):
    src = synthetic_trial(30, seed=4, object="corrugated_box", orientation_deg=135.0)
    t = read_trial(written)
    assert t.n_ticks == 30 and t.tactile_counts.dtype == np.uint16 and t.tactile_counts.shape == (30, 368, 3)
    np.testing.assert_array_equal(t.tactile_counts, src.tactile_counts)
    np.testing.assert_allclose(t.joint_pos_rad, src.joint_pos_rad)
    assert t.meta.object == "corrugated_box" and t.meta.orientation_deg == 135.0 and t.meta.seed == 4
    assert t.sim is not None and t.sim.contacts is not None and t.sim.contacts.link_names == ("link_3.0_tip",)
    info = read_info(written)
    assert info.n_ticks == 30 and info.has_sim and read_meta(written).success == src.meta.success


def test_write_leaves_no_temporary_and_never_a_partial_final(tmp_path: Path, monkeypatch):
    p = tmp_path / "t.h5"
    write_trial(synthetic_trial(10, seed=1), p)
    before = p.read_bytes()
    # a crash in the middle of writing: the final name keeps the previous, complete file
    import twin.core.trial as trial_mod

    def boom(_path):
        raise KeyboardInterrupt("simulated crash before rename")

    monkeypatch.setattr(trial_mod, "_seal", boom)
    with pytest.raises(KeyboardInterrupt):
        write_trial(synthetic_trial(20, seed=2), p)
    assert p.read_bytes() == before and read_trial(p).n_ticks == 10
    assert sorted(os.listdir(tmp_path)) == ["t.h5"]  # the temporary was removed


def test_invalid_trial_is_not_written(tmp_path: Path):
    t = synthetic_trial(10)
    t.tactile_counts = t.tactile_counts[:, :367]
    with pytest.raises(TrialError, match="tactile_counts"):
        write_trial(t, tmp_path / "bad.h5")
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("frac", [0.0, 0.001, 0.05, 0.3, 0.5, 0.8, 0.999])
def test_truncated_file(written: Path, tmp_path: Path, frac: float):
    raw = written.read_bytes()
    bad = tmp_path / "trunc.h5"
    bad.write_bytes(raw[: int(len(raw) * frac)])
    for fn in (read_trial, read_info):
        with pytest.raises(TrialError) as ei:
            fn(bad)
        msg = str(ei.value)
        assert str(bad) in msg and ("truncated" in msg or "empty" in msg)
    # without the seal check HDF5's own end-of-file check still catches it
    with pytest.raises(TrialError, match="trunc.h5"):
        read_trial(bad, verify=False)


def _chunk(path: Path, name: str) -> tuple[int, int]:
    with h5py.File(path, "r") as f:
        ci = f[name].id.get_chunk_info(0)
        return ci.byte_offset, ci.size


@pytest.mark.parametrize("field", ["tactile_counts", "joint_pos_rad", "leader_rad", "sim/object_pose"])
def test_bytes_flipped_in_a_dataset(written: Path, tmp_path: Path, field: str):
    off, size = _chunk(written, field)
    raw = bytearray(written.read_bytes())
    mid = off + size // 2
    for k in range(3):
        raw[mid + k] ^= 0x5A
    bad = tmp_path / "flip.h5"
    bad.write_bytes(bytes(raw))
    # the seal (CRC32 of the whole file) catches it before HDF5 parses anything
    with pytest.raises(TrialError, match=r"flip\.h5.*corrupt.*seal\.crc32"):
        read_trial(bad)
    with pytest.raises(TrialError, match="seal"):
        read_info(bad)
    # reading without the seal: the per-dataset checksum/gzip filter names the field
    leaf = field.split("/")[-1]
    with pytest.raises(TrialError, match=rf"flip\.h5.*field '{leaf}' is corrupt"):
        read_trial(bad, verify=False)


def test_random_flips_never_crash_or_pass(written: Path, tmp_path: Path):
    raw = written.read_bytes()
    rng = np.random.default_rng(0)
    bad = tmp_path / "r.h5"
    for _ in range(40):
        b = bytearray(raw)
        o = int(rng.integers(0, len(b)))
        if o < USERBLOCK and raw[o] == 0 and o > raw.index(b"\n"):
            continue  # padding after the seal text is not covered (and not read)
        b[o] ^= 0xFF
        bad.write_bytes(bytes(b))
        with pytest.raises(TrialError, match="r.h5"):
            read_trial(bad)


def _raw_file(path: Path, *, T: int = 5, taxels: int = 368, dtype=np.uint16, schema=SCHEMA, version=SCHEMA_VERSION,
              drop: str | None = None, drop_attr: str | None = None) -> Path:
    with h5py.File(path, "w") as f:
        attrs = dict(schema=schema, schema_version=version, domain="sim", object="sponge", orientation_deg=90.0,
                     seed=0, controller="demo", control_hz=20.0, n_ticks=T, params_json="{}", success_json="{}",
                     extra_json="{}")
        for k, v in attrs.items():
            if k != drop_attr:
                f.attrs[k] = v
        data = {"time_s": np.arange(T) / 20.0, "joint_pos_rad": np.zeros((T, 16), np.float32),
                "joint_vel_rad_s": np.zeros((T, 16), np.float32), "leader_rad": np.zeros((T, 16), np.float32),
                "tactile_counts": np.zeros((T, taxels, 3), dtype)}
        for k, v in data.items():
            if k != drop:
                f.create_dataset(k, data=v)
    return path


def test_unsealed_raw_file_reads(tmp_path: Path):
    t = read_trial(_raw_file(tmp_path / "ok.h5"))
    assert t.n_ticks == 5 and t.sim is None


def test_wrong_tactile_shape(tmp_path: Path):
    p = _raw_file(tmp_path / "t367.h5", taxels=367)
    for fn in (read_trial, read_info):
        with pytest.raises(TrialError, match=r"t367\.h5: field 'tactile_counts': expected shape \(T, 368, 3\), got \(5, 367, 3\)"):
            fn(p)


def test_wrong_tactile_dtype(tmp_path: Path):
    p = _raw_file(tmp_path / "tf.h5", dtype=np.float32)
    with pytest.raises(TrialError, match=r"tf\.h5: field 'tactile_counts': expected uint16 counts, got float32"):
        read_trial(p)


@pytest.mark.parametrize("name", ["time_s", "joint_pos_rad", "leader_rad", "tactile_counts"])
def test_missing_dataset(tmp_path: Path, name: str):
    p = _raw_file(tmp_path / "m.h5", drop=name)
    with pytest.raises(TrialError, match=rf"m\.h5: field '{name}' is missing"):
        read_trial(p)


def test_wrong_schema_and_version(tmp_path: Path):
    with pytest.raises(TrialError, match=r"s\.h5: attribute 'schema' is 'other'"):
        read_trial(_raw_file(tmp_path / "s.h5", schema="other"))
    with pytest.raises(TrialError, match=r"v\.h5: attribute 'schema_version' is 2.*newer"):
        read_trial(_raw_file(tmp_path / "v.h5", version=2))
    with pytest.raises(TrialError, match=r"a\.h5: attribute 'object' is missing"):
        read_trial(_raw_file(tmp_path / "a.h5", drop_attr="object"))


def test_tick_count_mismatch_and_bad_json(tmp_path: Path):
    p = _raw_file(tmp_path / "n.h5")
    with h5py.File(p, "a") as f:
        f.attrs["n_ticks"] = 7
    with pytest.raises(TrialError, match="n_ticks"):
        read_trial(p)
    p = _raw_file(tmp_path / "j.h5")
    with h5py.File(p, "a") as f:
        f.attrs["params_json"] = "{not json"
    with pytest.raises(TrialError, match="params_json"):
        read_meta(p)


def test_not_hdf5_and_missing(tmp_path: Path):
    p = tmp_path / "x.h5"
    p.write_text("hello")
    with pytest.raises(TrialError, match="x.h5"):
        read_trial(p)
    with pytest.raises(TrialError, match="no such trial file"):
        read_trial(tmp_path / "nope.h5")


def test_seal_records_size(written: Path):
    head = written.read_bytes()[:USERBLOCK]
    seal = json.loads(head.split(b" ", 1)[1].split(b"\n")[0])
    assert seal["size"] == written.stat().st_size


# ----------------------------------------------------------------------------- metadata checksum
def _flip_at(path: Path, out: Path, needle: bytes, k: int = 2, nth: int = 0) -> Path:
    raw = bytearray(path.read_bytes())
    hits = [i for i in range(len(raw)) if raw.startswith(needle, i)]
    assert len(hits) > nth, f"{needle!r} not in the file"
    raw[hits[nth] + k] ^= 0x01  # e.g. 'corrugated_box' -> 'cosrugated_box': still valid text
    out.write_bytes(bytes(raw))
    return out


@pytest.mark.parametrize("needle", [b"corrugated_box", b"uskin_4mm", b'"synthetic"'])
def test_flipped_attribute_byte_is_caught_without_verify(written: Path, tmp_path: Path, needle: bytes):
    bad = _flip_at(written, tmp_path / "meta.h5", needle)
    with pytest.raises(TrialError, match=r"meta\.h5: file is corrupt: CRC32 .*field 'seal\.crc32'"):
        read_trial(bad)
    for fn in (read_trial, read_info, read_meta):
        with pytest.raises(TrialError, match=r"meta\.h5: attributes are corrupt: CRC32 \w+ of the root attributes "
                                             r"does not match attribute 'attrs_crc32' .*field 'attrs_crc32'"):
            fn(bad, verify=False)


def test_flipped_contacts_attribute_is_caught_without_verify(written: Path, tmp_path: Path):
    bad = _flip_at(written, tmp_path / "links.h5", b"link_3.0_tip", k=5)
    with pytest.raises(TrialError, match=r"links\.h5: attributes are corrupt: .*field 'sim/contacts\.attrs_crc32'"):
        read_trial(bad, verify=False)
    assert read_info(bad, verify=False).meta.object == "corrugated_box"  # read_info does not read sim/contacts


def test_the_seal_keeps_a_copy_of_the_attribute_checksum(written: Path, tmp_path: Path):
    # the checksum attribute's name flipped: it is gone, but the seal's copy still guards the metadata
    nameless = _flip_at(written, tmp_path / "n.h5", b"attrs_crc32", k=0, nth=1)
    with h5py.File(nameless, "r") as f:
        assert "attrs_crc32" not in f.attrs and f.attrs["object"] == "corrugated_box"
    with pytest.raises(TrialError, match=r"n\.h5: attributes are corrupt: .* does not match the seal"):
        read_meta(nameless, verify=False)


def test_files_without_the_attribute_checksum_still_load(written: Path, tmp_path: Path):
    """Backwards compatibility: sealed files from before the attribute checksum (seal without it, no
    attribute) and unsealed ones read as before."""
    old = tmp_path / "old.h5"
    old.write_bytes(written.read_bytes())
    with h5py.File(old, "r+") as f:
        del f.attrs["attrs_crc32"]
        del f["sim/contacts"].attrs["attrs_crc32"]
    from twin.core.trial import SEAL_MAGIC
    import zlib

    raw = bytearray(old.read_bytes())
    seal = SEAL_MAGIC + json.dumps({"size": len(raw), "crc32": zlib.crc32(raw[USERBLOCK:])}).encode() + b"\n"
    raw[:USERBLOCK] = seal.ljust(USERBLOCK, b"\0")
    old.write_bytes(bytes(raw))
    for verify in (True, False):
        t = read_trial(old, verify=verify)
        assert t.meta.object == "corrugated_box" and t.sim.contacts.link_names == ("link_3.0_tip",)
    assert read_trial(_raw_file(tmp_path / "unsealed.h5"), verify=False).n_ticks == 5


# ----------------------------------------------------------------------------- one TrialError per damage
def _bytes_case(data: bytes):
    def make(written: Path, p: Path) -> Path:
        p.write_bytes(data)
        return p
    return make


def _edited(fn):
    def make(written: Path, p: Path) -> Path:
        p.write_bytes(fn(written.read_bytes()))
        return p
    return make


DAMAGE = [
    ("empty", _bytes_case(b""), r"file is empty \(0 bytes; field 'superblock' missing"),
    ("one byte", _bytes_case(b"\x89"), r"not an HDF5 file: bad signature \(field 'superblock'.*1 bytes\)"),
    ("signature prefix", _bytes_case(b"\x89HDF\r\n\x1a"), r"not an HDF5 file: bad signature"),
    ("zeros", _bytes_case(bytes(4096)), r"not an HDF5 file: bad signature \(field 'superblock': no HDF5 signature "
                                        r"at byte 0 or 512"),
    ("text", _bytes_case(b"hello"), r"not an HDF5 file: bad signature"),
    ("seal only", _edited(lambda raw: raw[:USERBLOCK]), r"file is truncated: 512 bytes, the seal says \d+ "
                                                         r"\(field 'seal\.size'\)"),
    ("trailing bytes", _edited(lambda raw: raw + b"\0" * 10), r"file has trailing bytes: \d+ bytes, the seal says "
                                                               r"\d+ \(field 'seal\.size'\)"),
    ("seal JSON", _edited(lambda raw: raw[:20] + b"\x01" + raw[21:]), r"field 'seal' \(user block\) is corrupt"),
    ("superblock", _edited(lambda raw: raw[:USERBLOCK] + b"\0" * 8 + raw[USERBLOCK + 8:]),
     r"not an HDF5 file: bad signature \(field 'superblock': no HDF5 signature at byte 0 or 512, 1024"),
]


@pytest.mark.parametrize("case", DAMAGE, ids=[c[0] for c in DAMAGE])
def test_each_damage_gives_one_trial_error_naming_file_and_field(written: Path, tmp_path: Path, case):
    _, make, want = case
    p = make(written, tmp_path / "dmg.h5")
    for fn in (read_trial, read_info):
        with pytest.raises(TrialError, match=want) as ei:
            fn(p)
        msg = str(ei.value)
        assert msg.startswith(f"{p}: ") and ("field '" in msg or "attribute '" in msg), msg


@pytest.mark.parametrize("case", [c for c in DAMAGE if c[0] != "trailing bytes"],
                         ids=lambda c: c[0])
def test_the_same_damage_without_verify(written: Path, tmp_path: Path, case):
    """verify=False reads only the user block and headers, and names the same problem."""
    _, make, want = case
    p = make(written, tmp_path / "dmg.h5")
    with pytest.raises(TrialError, match=want) as ei:
        read_trial(p, verify=False)
    assert str(ei.value).startswith(f"{p}: ")


def test_missing_file_names_the_path_field(tmp_path: Path):
    with pytest.raises(TrialError, match=r"nope\.h5: no such trial file \(field 'path'"):
        read_info(tmp_path / "nope.h5")
    with pytest.raises(TrialError, match=r"no such trial file \(field 'path'"):
        read_trial(tmp_path)  # a directory


def test_the_imitation_label_round_trips_and_defaults_to_the_command(tmp_path: Path):
    src = synthetic_trial(30, seed=4)
    assert src.leader_label_rad is None and src.leader_target_rad is src.leader_rad
    src.leader_label_rad = src.leader_rad + np.float32(0.01)
    t = read_trial(write_trial(src, tmp_path / "label.h5"))
    np.testing.assert_array_equal(t.leader_label_rad, src.leader_label_rad)
    np.testing.assert_array_equal(t.leader_target_rad, src.leader_label_rad)
    src.leader_label_rad = src.leader_rad[:20]
    with pytest.raises(TrialError, match="leader_label_rad"):
        write_trial(src, tmp_path / "bad.h5")
