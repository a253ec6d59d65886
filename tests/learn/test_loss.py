import numpy as np
import torch

from twin.learn.loss import sequence_loss


def test_loss_matches_hand_computation_with_padding():
    rng = np.random.default_rng(0)
    B, T = 2, 4
    lengths = [4, 3]
    d = {m: rng.random((B, T, n)).astype(np.float32) for m, n in (("joint", 16), ("leader", 16), ("tactile", 912))}
    y = {m: rng.random((B, T, v.shape[-1])).astype(np.float32) for m, v in d.items()}
    mask = np.zeros((B, T), bool)
    for b, n in enumerate(lengths):
        mask[b, :n] = True
    # hand computation: eq. 4-5, prediction at t vs data at t+1, k_m = 0.1, valid t = 0..len-2
    expect_seq = []
    for b, n in enumerate(lengths):
        s = 0.0
        for m in ("joint", "leader", "tactile"):
            for t in range(n - 1):
                s += 0.1 * np.sum((y[m][b, t].astype(np.float64) - d[m][b, t + 1]) ** 2) / d[m].shape[-1]
        expect_seq.append(s)
    expect = np.mean(expect_seq)
    tt = {m: torch.from_numpy(v) for m, v in d.items()}
    ty = {m: torch.from_numpy(v) for m, v in y.items()}
    L = sequence_loss(ty["joint"], ty["leader"], ty["tactile"], tt["joint"], tt["leader"], tt["tactile"],
                      torch.from_numpy(mask))
    assert abs(float(L.total) - expect) < 1e-5
    assert np.allclose([float(L.per_seq["joint"][b] + L.per_seq["leader"][b] + L.per_seq["tactile"][b]) for b in range(B)],
                       expect_seq, atol=1e-5)
    assert L.n_steps.tolist() == [3, 2]
    # padding is masked: garbage in the padded tick changes nothing
    for m in tt:
        tt[m][1, 3] = 1e6
        ty[m][1, 2:] = -1e6
    L2 = sequence_loss(ty["joint"], ty["leader"], ty["tactile"], tt["joint"], tt["leader"], tt["tactile"],
                       torch.from_numpy(mask))
    assert abs(float(L2.total) - expect) < 1e-5


def test_tiny_example_by_hand():
    # one sequence, T=2, predictions all 0; data at t=1 all 0.5 -> E_m = 0.25 each, total = 3 * 0.1 * 0.25
    z = lambda n: torch.zeros(1, 2, n)
    d = lambda n: torch.stack([torch.zeros(n), torch.full((n,), 0.5)])[None]
    L = sequence_loss(z(16), z(16), z(912), d(16), d(16), d(912), torch.ones(1, 2, dtype=torch.bool))
    assert abs(float(L.total) - 0.075) < 1e-7
    assert abs(float(L.per_modality["tactile"]) - 0.025) < 1e-7
