"""find_trials + TrialIndex: metadata only, filtering, deterministic stratified split."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from twin.data import write_trial
from twin.orchestrate.plan import paper_plan
from twin.data.dataset import TrialIndex, find_trials
from twin.data.synthetic import synthetic_trial


@pytest.fixture(scope="module")
def paper_dir(tmp_path_factory) -> Path:
    """The paper's 240-trial plan as tiny synthetic files (+ a few real-domain ones)."""
    d = tmp_path_factory.mktemp("paper")
    for t in paper_plan():
        write_trial(synthetic_trial(3, seed=t.seed, object=t.object, orientation_deg=t.orientation_deg,
                                    with_sim=False, success=t.seed % 4 != 0), d / "sim" / t.filename())
    for s in range(5):
        write_trial(synthetic_trial(4, seed=s, object="sponge", domain="real"), d / "real" / f"sponge_real_{s}.h5")
    (d / "sim" / ".staging").mkdir()
    (d / "sim" / ".staging" / "hidden.h5").write_bytes(b"x")
    (d / "sim" / ".x.h5.123.ab.tmp").write_bytes(b"x")
    return d


def test_find_trials(paper_dir: Path):
    all_ = find_trials(paper_dir)
    assert len(all_) == 245 and all_ == sorted(all_, key=str)
    assert find_trials([paper_dir / "real", str(paper_dir / "real" / "*.h5")]) == find_trials(paper_dir / "real")
    assert len(find_trials(str(paper_dir / "sim" / "sponge_*.h5"))) == 60
    with pytest.raises(FileNotFoundError, match="nope"):
        find_trials(paper_dir / "nope")
    with pytest.raises(FileNotFoundError, match="matches no"):
        find_trials(str(paper_dir / "*.nothing"))


def test_index_filter_and_summary(paper_dir: Path):
    idx = TrialIndex.build(paper_dir)
    assert len(idx) == 245 and idx.n_frames == 240 * 3 + 5 * 4
    sim = idx.filter(domain="sim")
    assert len(sim) == 240
    r = sim.filter(objects="corrugated_box", orientations=45)[0]
    assert (r.domain, r.object, r.orientation_deg, r.n_ticks) == ("sim", "corrugated_box", 45.0, 3)
    assert len(sim.filter(objects=["stuffed_apple"])) == 60
    assert len(sim.filter(success=True)) == 180 and len(idx.filter(domain="real")) == 5
    assert idx.summary()["strata"]["sim/pet_bottle_bag/90"] == 20


def test_split_is_stratified_and_deterministic(paper_dir: Path, tmp_path: Path):
    sim = TrialIndex.build(paper_dir / "sim")
    train, val = sim.split(0.2, seed=0)
    assert (len(train), len(val)) == (192, 48)  # the paper's 192 / 48
    assert not set(train.paths) & set(val.paths)
    for key, recs in val.groups().items():
        assert len(recs) == (12 if key[1] in ("stuffed_apple", "sponge") else 4)
    # same seed -> same split; another seed -> another split
    assert sim.split(0.2, seed=0)[1].paths == val.paths
    assert sim.split(0.2, seed=1)[1].paths != val.paths
    # independent of where the files live and of other objects being present
    copy = tmp_path / "copy"
    shutil.copytree(paper_dir / "sim", copy, ignore=shutil.ignore_patterns("sponge_*"))
    val2 = TrialIndex.build(copy, on_error="skip").split(0.2, seed=0)[1]
    names = sorted(p.name for p in val.paths if not p.name.startswith("sponge_"))
    assert sorted(p.name for p in val2.paths) == names


def test_bad_file_raises_or_is_skipped(paper_dir: Path, tmp_path: Path):
    shutil.copytree(paper_dir / "real", tmp_path / "r")
    bad = tmp_path / "r" / "sponge_real_2.h5"
    bad.write_bytes(bad.read_bytes()[:1000])
    with pytest.raises(Exception, match="sponge_real_2.h5"):
        TrialIndex.build(tmp_path / "r")
    idx = TrialIndex.build(tmp_path / "r", on_error="skip")
    assert len(idx) == 4 and idx.errors[0][0] == bad
