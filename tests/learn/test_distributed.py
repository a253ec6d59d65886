"""Data-parallel training (torch.distributed, gloo on the CPU): 2 processes = 1 process on the same
global batch."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

K = {"joint": 0.1, "leader": 0.1, "tactile": 0.1}


def _global_batch():
    """4 synthetic sequences of different lengths (so shards pad differently from the whole batch)."""
    from twin.hand import load_hand
    from twin.learn.data import sequence_from_trial
    from twin.data.synthetic import synthetic_trial
    from twin.learn.train import fit_normalizer

    spec = load_hand()
    seqs = [sequence_from_trial(synthetic_trial(n, spec=spec, seed=i, object=("corrugated_box", "sponge")[i % 2]),
                                spec) for i, n in enumerate((14, 9, 12, 7))]
    return seqs, fit_normalizer(seqs)


def _model():
    from twin.learn.model import build_model

    torch.manual_seed(0)
    return build_model("vit_lstm", alive=[True] * 15 + [False] * 4)


def _grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters()}


def _worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    """One rank: its shard of the global batch, backward, the trainer's gradient all-reduce."""
    import torch.distributed as dist

    from twin.learn.data import collate
    from twin.learn.train import allreduce_gradients, batch_to_device, compute_loss, shard

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        seqs, norm = _global_batch()
        model = _model()
        t = batch_to_device(collate(shard(seqs, rank, world), norm), torch.device("cpu"))
        compute_loss(model, t, K).total.backward()
        allreduce_gradients(model.parameters(), world)
        torch.save(_grads(model), Path(out_dir) / f"grads_{rank}.pt")
    finally:
        dist.destroy_process_group()


@pytest.mark.processes
def test_two_gloo_processes_give_the_single_process_gradient(tmp_path):
    import torch.multiprocessing as mp

    from twin.learn.data import collate
    from twin.learn.train import batch_to_device, compute_loss

    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    seqs, norm = _global_batch()
    model = _model()
    compute_loss(model, batch_to_device(collate(seqs, norm), torch.device("cpu")), K).total.backward()
    ref = _grads(model)
    for rank in (0, 1):
        got = torch.load(tmp_path / f"grads_{rank}.pt", weights_only=True)
        assert set(got) == set(ref)
        for n, g in ref.items():
            err = float((got[n] - g).abs().max())
            assert err <= 1e-6 * max(float(g.abs().max()), 1e-12), (rank, n, err, float(g.abs().max()))


@pytest.mark.processes
def test_torchrun_two_processes_train_like_one(tmp_path, trial_dirs):
    """``torchrun --nproc_per_node 2 -m twin.learn.train``: one summary, and the first step's global
    loss equals that of a single process on the same batch."""
    from twin.config import save_config
    from twin.learn.data import SourceConfig
    from twin.learn.train import OptimConfig, TrainConfig, train

    cfg = TrainConfig(out_dir=str(tmp_path / "ddp"))
    cfg.data.sources = [SourceConfig(path=str(trial_dirs["sim"]), weight=1.0, name="sim")]
    cfg.data.val_fraction = 0.34
    cfg.data.max_ticks = 16
    cfg.optim = OptimConfig(steps=1, batch_size=4, lr=1e-3, log_every=1, val_every=0, ckpt_every=0, device="cpu",
                            num_threads=1)
    save_config(cfg, tmp_path / "ddp.toml")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "twin.learn.train", "--config", str(tmp_path / "ddp.toml"), "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)  # rank 0 alone prints it
    assert summary["step"] == 1
    ddp = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert ddp["extra"]["world_size"] == 2

    single = train(cfg, out_dir=tmp_path / "single", progress=False, tensorboard=False)
    one = torch.load(single.last, weights_only=True)
    assert one["extra"]["world_size"] == 1
    assert ddp["extra"]["loss"] == pytest.approx(one["extra"]["loss"], rel=1e-6)
