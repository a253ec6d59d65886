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


def test_bench_tiny_shape_keys_and_losses_match():
    """The learn bench section at a tiny shape: every key is there and the fast paths give the
    reference loss (no assertion on speed)."""
    from twin.learn.bench import VARIANTS, bench

    r = bench(quick=True, batch=2, ticks=12, reps=1)
    assert r["batch_B_x_T"] == "2x12" and r["params_vit_lstm"] == 1_580_836 and r["torch_threads_training"] == 1
    for name, _, _ in VARIANTS:
        for key in ("loss", "grad_rel_err", "step_s", "train_seq_per_s"):
            assert f"{key}_{name}" in r, f"{key}_{name}"
        assert r[f"step_s_{name}"] > 0
    assert {"speedup_fast", "speedup_fast_bf16", "policy_tick_ms_mean"} <= set(r)
    assert r["losses_match"] is True
    assert abs(r["loss_fast"] - r["loss_reference"]) <= 1e-6 * r["loss_reference"]
    assert r["grad_rel_err_fast"] < 1e-5
    assert "bf16_loss_3_sig" in r and abs(r["loss_fast_bf16"] - r["loss_reference"]) <= 1e-3 * r["loss_reference"]
    assert r["grad_rel_err_fast_bf16"] < 2e-2
    assert r["policy_tick_ms_mean"] > 0
