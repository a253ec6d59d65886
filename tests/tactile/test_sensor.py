"""SimTactileSensor: rate and latency independent of physics, seeded, on a world-like scene."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pybullet as p
import pytest

from twin.tactile.scenes import make_box, module_frame, only_collide_with
from twin.tactile.sensor import SimTactileSensor


def _world(scene, body):
    """A stand-in exposing the attributes twin.sim.world.World will have (raw pybullet underneath)."""
    obj = SimpleNamespace(body_id=body, is_soft=False, spec=SimpleNamespace(friction=0.8))
    w = SimpleNamespace(client_id=scene.client_id, hand_id=scene.hand_id, link_index=scene.link_index, object=obj,
                        table_id=None, time_s=0.0, substeps_per_tick=4)

    def step_physics():
        p.stepSimulation(physicsClientId=scene.client_id)
        w.time_s += 1.0 / 240.0

    w.step_physics = step_physics
    return w


@pytest.mark.parametrize("rate_hz,latency_s", [(20.0, 0.0), (83.0, 0.03)])
def test_rate_latency_and_contact(rigid_scene, hand, rate_hz, latency_s):
    sc, cid = rigid_scene, rigid_scene.client_id
    c, n, _, _ = module_frame(sc, "10")
    plate = make_box(cid, (0.002, 0.012, 0.012), c + n * 0.002, mass_kg=0.01)
    only_collide_with(sc, plate, ["link_1.0"])
    w = _world(sc, plate)
    s = SimTactileSensor(w, rate_hz=rate_hz, latency_s=latency_s, seed=0, spec=hand)
    times = []
    for _ in range(240):  # 1 s of physics at 240 Hz
        pos = p.getBasePositionAndOrientation(plate, physicsClientId=cid)[0]
        p.applyExternalForce(plate, -1, list(-n * 2.0), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        w.step_physics()
        got = s.maybe_sample(w.time_s)
        if got is not None:
            times.append(got.time_s)
        last = s.latest(w.time_s)
        assert last.time_s <= w.time_s - latency_s + 1e-9 or last is s._rest
    assert abs(len(times) - rate_hz) <= 1
    assert np.allclose(np.diff(times), 1 / rate_hz, atol=1 / 240 + 1e-9)
    out = s.latest(w.time_s)
    assert out.counts.shape == (368, 3) and out.counts.dtype == np.uint16
    idx = hand.layout.module_indices["10"]
    assert out.forces_N[idx, 2].sum() == pytest.approx(2.0, rel=0.15)
    assert out.true_forces_N[idx, 2].sum() == pytest.approx(2.0, rel=0.05)
    assert s.param_id.startswith("uskin_default-")


def test_seeded_reset_reproduces(rigid_scene, hand):
    w = _world(rigid_scene, None)
    w.object = None
    s = SimTactileSensor(w, seed=1, spec=hand)
    a = [s.maybe_sample(t) for t in np.arange(0, 0.5, 1 / 240)]
    s.reset(seed=1)
    b = [s.maybe_sample(t) for t in np.arange(0, 0.5, 1 / 240)]
    a = [x.counts for x in a if x is not None]
    b = [x.counts for x in b if x is not None]
    assert len(a) == len(b) == 10
    np.testing.assert_array_equal(np.stack(a), np.stack(b))


def test_bad_settings_raise(rigid_scene, hand):
    w = _world(rigid_scene, None)
    with pytest.raises(ValueError, match="rate_hz"):
        SimTactileSensor(w, rate_hz=200.0, spec=hand)
    with pytest.raises(ValueError, match="latency_s"):
        SimTactileSensor(w, latency_s=-1.0, spec=hand)


def test_sensor_follows_a_new_object(rigid_scene, hand):
    """The sensor reads the world's bodies again when its object changes (no stale body list)."""
    sc, cid = rigid_scene, rigid_scene.client_id
    w = _world(sc, None)
    w.object = None
    s = SimTactileSensor(w, seed=0, spec=hand)
    c, n, _, _ = module_frame(sc, "10")
    plate = make_box(cid, (0.002, 0.012, 0.012), c + n * 0.002, mass_kg=0.01)
    only_collide_with(sc, plate, ["link_1.0"])
    for _ in range(60):
        pos = p.getBasePositionAndOrientation(plate, physicsClientId=cid)[0]
        p.applyExternalForce(plate, -1, list(-n * 2.0), list(pos), p.WORLD_FRAME, physicsClientId=cid)
        w.step_physics()
    assert not s.sample_now(w.time_s).true_forces_N.any()  # no object yet
    w.object = SimpleNamespace(body_id=plate, is_soft=False, spec=SimpleNamespace(friction=0.8))
    idx = hand.layout.module_indices["10"]
    assert s.sample_now(w.time_s).true_forces_N[idx, 2].sum() == pytest.approx(2.0, rel=0.05)


def test_world_bodies_use_the_applied_object_friction(rigid_scene, hand):
    """The object's friction is the one in force: the engine's (the world randomises it: nominal x scale),
    for a soft object the applied value the world recorded, else the spec's."""
    from twin.tactile.sensor import world_bodies

    sc, cid = rigid_scene, rigid_scene.client_id
    plate = make_box(cid, (0.002, 0.012, 0.012), [0.3, 0.0, 0.0], mass_kg=0.01, friction=0.8)
    w = _world(sc, plate)  # its record says 0.8 (nominal)
    p.changeDynamics(plate, -1, lateralFriction=0.8 * 1.13, physicsClientId=cid)  # what the world applied
    assert world_bodies(w)[0].friction == pytest.approx(0.8 * 1.13)
    s = SimTactileSensor(w, seed=0, spec=hand)
    assert s._bodies()[0].friction == pytest.approx(0.8 * 1.13)
    soft = SimpleNamespace(body_id=plate, is_soft=True, spec=SimpleNamespace(friction=0.8, name="sponge"))
    w.object = soft
    assert world_bodies(w)[0].friction == pytest.approx(0.8)  # nothing recorded: the spec's
    w.scene_params = lambda: {"object": "sponge", "friction": 0.7}
    assert world_bodies(w)[0].friction == pytest.approx(0.7)  # the scene parameters of the last reset
    w.scene_params = lambda: {"object": "duck_figure", "friction": 0.3}
    assert world_bodies(w)[0].friction == pytest.approx(0.8)  # another object's: not used
    soft.friction = 0.65
    assert world_bodies(w)[0].friction == pytest.approx(0.65)  # an applied value on the record


def test_world_bodies_follow_the_randomised_world():
    """On the real World (randomisation on): object and lawn frictions are the randomised ones."""
    from twin.sim.objects import load_object_spec
    from twin.sim.world import World
    from twin.tactile.sensor import world_bodies

    nominal = load_object_spec("corrugated_box").friction
    w = World()
    try:
        scales = []
        for seed in (0, 3):
            w.reset(seed=seed)
            obj, table = world_bodies(w)
            sp = w.scene_params()
            assert sp["randomized"] and sp["object"] == "corrugated_box"
            assert obj.body_id == w.object.body_id and table.body_id == w.table_id
            assert obj.friction == pytest.approx(nominal * sp["friction_scale"])
            assert table.friction == pytest.approx(sp["lawn_friction"])
            scales.append(sp["friction_scale"])
        assert scales[0] != scales[1]
    finally:
        w.close()
