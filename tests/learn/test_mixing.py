import numpy as np
import pytest

from twin.learn.data import DataConfig, MixingSampler, SourceConfig, collate, load_mixed, normalized_weights


def test_sampler_shares_within_2_percent_whatever_the_source_size():
    sizes, weights = [3, 50, 7], [0.2, 0.5, 0.3]  # shares do not follow the sizes
    s = MixingSampler(sizes, weights, np.random.default_rng(0))
    draws = s.draw(10_000)
    src = np.array([d[0] for d in draws])
    shares = np.bincount(src, minlength=3) / len(src)
    print("shares", shares)
    assert np.all(np.abs(shares - np.array(weights)) < 0.02)
    for i, n in enumerate(sizes):  # uniform within a source, all trials reachable
        idx = [d[1] for d in draws if d[0] == i]
        assert min(idx) == 0 and max(idx) == n - 1
    # unnormalised weights mean the same shares; seeded = reproducible
    a = MixingSampler(sizes, [2, 5, 3], np.random.default_rng(1)).draw(100)
    b = MixingSampler(sizes, [0.2, 0.5, 0.3], np.random.default_rng(1)).draw(100)
    assert a == b


def test_endpoints_zero_and_one():
    s = MixingSampler([10, 10], [0.0, 1.0], np.random.default_rng(0))
    assert {d[0] for d in s.draw(2000)} == {1}  # weight 0: never drawn; a single weight-1 source: only it
    assert np.array_equal(normalized_weights([1.0, 1.0], [5, 0]), [1.0, 0.0])  # an empty source gets no share
    with pytest.raises(ValueError):
        normalized_weights([0.0, 0.0], [5, 5])


def test_load_mixed_endpoints_and_domain_tags(trial_dirs, hand):
    from twin.learn.train import fit_normalizer

    cfg = DataConfig(sources=[SourceConfig(path=str(trial_dirs["sim"]), weight=1.0),
                              SourceConfig(path=str(trial_dirs["real"] / "*.h5"), weight=0.0)], val_fraction=0.25)
    ds = load_mixed(cfg, hand, progress=False)
    assert ds.train_sizes == [4, 0]  # (6 trials, 2 val) weight 0: removed from training ...
    assert len(ds.val[1]) == 2 and {s.domain for s in ds.val[1]} == {"real"}  # ... but still validated
    assert {s.domain for s in ds.training_sequences()} == {"sim"}
    # train/val disjoint, deterministic
    tr = {s.path for s in ds.train[0]}
    va = {s.path for s in ds.val[0]}
    assert not tr & va and len(tr | va) == 6
    assert {s.path for s in load_mixed(cfg, hand, progress=False).val[0]} == va
    cfg.sources[1].weight = 0.5
    ds2 = load_mixed(cfg, hand, progress=False)
    norm = fit_normalizer(ds2.training_sequences())
    draws = ds2.sampler(np.random.default_rng(0)).draw(8)
    b = collate([ds2.train[s][i] for s, i in draws], norm)
    assert b.domains == [ds2.train[s][i].domain for s, i in draws]
    assert b.tactile.shape == (8, 40, 19, 48) and b.mask.all()
    with pytest.raises(FileNotFoundError, match="sources\\[0\\]"):
        load_mixed(DataConfig(sources=[SourceConfig(path=str(trial_dirs["root"] / "nothing"))]), hand)


def test_collate_pads_without_repeating(trial_dirs, hand):
    from twin.core.trial import read_trial
    from twin.learn.data import sequence_from_trial
    from twin.learn.train import fit_normalizer

    files = sorted(trial_dirs["sim"].glob("*.h5"))
    a = sequence_from_trial(read_trial(files[0]), hand)
    b = sequence_from_trial(read_trial(files[1]), hand, max_ticks=25)
    norm = fit_normalizer([a, b])
    batch = collate([a, b], norm)
    assert batch.lengths.tolist() == [40, 25]
    assert batch.mask[1, :25].all() and not batch.mask[1, 25:].any()
    assert np.all(batch.joint[1, 25:] == 0) and np.all(batch.tactile[1, 25:] == 0)


def test_failed_demonstrations_are_left_out_of_training_unless_kept(tmp_path, hand):
    from twin.core.trial import write_trial
    from twin.data.synthetic import synthetic_trial

    for k, ok in enumerate([True, True, False, True, False, None]):  # None: never evaluated (real)
        tr = synthetic_trial(20, spec=hand, object="box", seed=k)
        if ok is not None:
            tr.meta.success = {"success": ok, "aligned": ok, "held": ok}
        write_trial(tr, tmp_path / "mix" / f"t{k}.h5")
    cfg = DataConfig(sources=[SourceConfig(path=str(tmp_path / "mix"))], val_fraction=0.0)
    ds = load_mixed(cfg, hand, progress=False)
    assert sorted(s.path.rsplit("/", 1)[-1] for s in ds.train[0]) == ["t0.h5", "t1.h5", "t3.h5", "t5.h5"]
    assert ds.summary()[0]["failed_dropped"] == 2
    cfg.sources[0].failures = "keep"
    assert load_mixed(cfg, hand, progress=False).train_sizes == [6]
    for k in (0, 1, 3, 5):
        (tmp_path / "mix" / f"t{k}.h5").unlink()
    cfg.sources[0].failures = "drop"
    with pytest.raises(ValueError, match=r"sources\[0\].*all 2 trials.*failed"):
        load_mixed(cfg, hand, progress=False)
    with pytest.raises(ValueError, match="failures"):
        SourceConfig(path="x", failures="some").validate()
