"""A partial press on a uSPa44 module reads like the real modules: a lit patch and a negative rim."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from twin.tactile.field import ContactField
from twin.tactile.scenes import link_pose, make_box, only_collide_with, quat_from_axes
from twin.tactile.transducer import load_transducer

from _tactile_helpers import push, ref

MODULE = "10"  # uSPa44 on link_1.0


def _real_module_stats(real_dir) -> tuple[float, float, float]:
    """Median over the 12 real module recordings, at the frames above half the peak summed z: taxels
    above 3 sigma of the rest noise, below -3 sigma, and the lowest z over the highest."""
    lit, neg, low = [], [], []
    for f in sorted((real_dir / "uskin_module_logs").glob("*.npz")):
        c = np.load(f)["counts"].astype(float)
        d = c - np.median(c[:10], axis=0)
        z = d[:, :, 2]
        sig = d[:10, :, 2].std()
        zz = z[z.sum(axis=1) > 0.5 * z.sum(axis=1).max()]
        lit.append(np.mean((zz > 3 * sig).sum(axis=1)))
        neg.append(np.mean((zz < -3 * sig).sum(axis=1)))
        low.append(np.mean(zz.min(axis=1) / zz.max(axis=1)))
    return float(np.median(lit)), float(np.median(neg)), float(np.median(low))


def _partial_press(scene, hand, transducer, force_N=3.0) -> np.ndarray:
    """A flat indenter over columns 1-3 of the module's 4 (its edge on the cell boundary of columns 0
    and 1) pressed with ``force_N``: (16,) z reading, N."""
    cid = scene.client_id
    lay = hand.layout
    idx = lay.module_indices[MODULE]
    pos, rot = link_pose(cid, scene.hand_id, scene.link_index["link_1.0"])
    P = lay.pos_m[idx] @ rot.T + pos
    n = (lay.normal[idx] @ rot.T).mean(axis=0)
    n /= np.linalg.norm(n)
    col = lay.col[idx]
    u = P[col == 3].mean(axis=0) - P[col == 0].mean(axis=0)
    pitch = np.linalg.norm(u) / 3
    u -= n * (u @ n)
    u /= np.linalg.norm(u)
    blk = make_box(cid, (0.002, 1.5 * pitch, 2.5 * pitch), P[col >= 1].mean(axis=0) + n * 0.0022,
                   orn=quat_from_axes(n, u, np.cross(n, u)), mass_kg=0.05, friction=0.8)
    only_collide_with(scene, blk, ["link_1.0"])
    p.changeDynamics(blk, -1, localInertiaDiagonal=[10.0] * 3, physicsClientId=cid)  # it must not tilt
    push(scene, blk, lambda i: -n * force_N, 150)
    field = ContactField(cid, scene.hand_id, scene.link_index, hand)
    out = field.compute([ref(blk, 0.8)])
    assert out[idx, 2].sum() == pytest.approx(force_N, rel=0.05)
    assert out[idx[col == 0], 2].sum() < 0.01 * force_N  # the uncovered column carries (almost) nothing
    return transducer.transduce(out)[idx, 2]


@pytest.mark.parametrize("force_N", [3.0, 6.0])
def test_partial_press_has_a_negative_rim_like_real_modules(rigid_scene, hand, real_dir, force_N):
    tr = load_transducer(spec=hand, seed=0)
    z = _partial_press(rigid_scene, hand, tr, force_N)
    sig = 3 * tr.params.noise_std_z_LSB / tr.params.sensitivity_z_LSB_per_N  # 3 sigma of rest noise, N
    lit, neg = int((z > sig).sum()), int((z < -sig).sum())
    real_lit, real_neg, real_low = _real_module_stats(real_dir)
    assert abs(lit - real_lit) <= 0.3 * real_lit
    assert neg >= 3 and abs(neg - real_neg) <= 0.3 * real_neg + 1
    assert z.min() / z.max() == pytest.approx(real_low, rel=0.3)
    assert z.sum() == pytest.approx(force_N, rel=0.1)  # the rim is zero-sum: the summed reading is kept


def test_without_the_rim_nothing_reads_negative(rigid_scene, hand):
    from dataclasses import replace

    from twin.tactile.transducer import Transducer

    base = load_transducer(spec=hand, seed=0)
    tr = Transducer.from_params(replace(base.params, rim_frac=0.0), spec=hand, baseline=base.baseline, seed=0)
    z = _partial_press(rigid_scene, hand, tr)
    assert (z > -1e-9).all()
