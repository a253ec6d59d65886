import json

from twin.learn.analysis import token_groups


def test_token_groups(hand):
    g = token_groups(hand.tokens.module_ids)
    assert set(g) == {"thumb", "index", "middle", "ring", "palm"}
    assert sum(len(v) for v in g.values()) == 19
    assert all(hand.tokens.module_ids[i].startswith("5") for i in g["palm"])


def test_analyze_writes_figures(trained_run, trial_dirs, tmp_path, capsys):
    from twin.cli import main

    out = tmp_path / "ana"
    rc = main(["analyze", "--checkpoint", str(trained_run.best), str(trial_dirs["sim"]), str(trial_dirs["real"]),
               "--out", str(out), "--max-attention-plots", "2"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["trials"] == 10
    assert (out / "pca_orientation.png").stat().st_size > 1000 and (out / "pca_object.png").is_file()
    assert len(list(out.glob("attention_*.png"))) == 2
    assert len(s["pca_explained_variance_ratio"]) == 2


def test_bench_quick_losses_equal():
    from twin.learn.bench import bench

    r = bench(quick=True)
    assert r["losses_equal"] is True and r["params_vit_lstm"] == 1_580_836
    assert r["policy_tick_ms_mean"] > 0 and r["train_seq_per_s_batched"] > 0
