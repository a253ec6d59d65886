"""`twin bench`'s tactile trial measurement: two passes over one demonstrator trial."""
from __future__ import annotations

import pytest

from twin.tactile import kernels
from twin.tactile.bench import _world_trial


@pytest.mark.skipif(not kernels.enabled(), reason="numba is not installed")
def test_trial_pass_times_the_loop_and_compares_with_the_reference():
    r = _world_trial("corrugated_box", 40)  # the fingers touch the box from tick ~21
    assert r["taxels_lit"] > 0
    assert r["max_field_diff_N"] < 1e-9
    for k in ("physics_ms_per_tick", "emulation_ms_per_sample", "reference_ms_per_sample",
              "reference_physics_ms_per_tick"):
        assert r[k] > 0, k
