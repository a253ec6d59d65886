import numpy as np
import torch

from twin.learn.normalizer import Normalizer


def _fit(rng):
    a = rng.normal(0, 1, (50, 5))
    a[:, 3] = 7.0  # constant channel
    a[:, 4] = 2.0 + 1e-9 * rng.random(50)  # near-constant channel
    return Normalizer.fit({"joint": [a[:25], a[25:]]}, {"joint": 1e-3}), a


def test_bounds_map_to_point1_point9_and_inverse_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    n, a = _fit(rng)
    y = n.forward("joint", a)
    assert np.allclose(y[:, :3].min(0), 0.1) and np.allclose(y[:, :3].max(0), 0.9)
    assert np.allclose(n.inverse("joint", y), a, rtol=0, atol=1e-12)
    x = rng.normal(0, 3, (10, 5))  # also outside the fitted range (no clipping)
    assert np.allclose(n.inverse("joint", n.forward("joint", x)), x, rtol=0, atol=1e-12)
    # near-constant channels are widened: finite, centred at 0.5
    assert np.isfinite(y).all() and np.allclose(y[:, 3:], 0.5, atol=1e-5)
    assert (n.bounds["joint"].hi - n.bounds["joint"].lo >= 1e-3 - 1e-15).all()
    # torch tensors (float64 exact, float32 to float precision)
    t = torch.from_numpy(x)
    assert torch.allclose(n.inverse("joint", n.forward("joint", t)), t, rtol=0, atol=1e-12)
    t32 = t.float()
    assert torch.allclose(n.inverse("joint", n.forward("joint", t32)), t32, atol=1e-5)
    # JSON round trip is exact
    n.save(tmp_path / "n.json")
    m = Normalizer.load(tmp_path / "n.json")
    assert np.array_equal(m.bounds["joint"].lo, n.bounds["joint"].lo)
    assert np.array_equal(m.forward("joint", x), n.forward("joint", x))


def test_bad_json_names_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"schema": "nope"}')
    try:
        Normalizer.load(p)
    except ValueError as exc:
        assert "bad.json" in str(exc) and "schema" in str(exc)
    else:
        raise AssertionError("no error")
