"""World physics: stability for every object, determinism, table retract, PD loop, API shape."""
from __future__ import annotations

import numpy as np
import pytest

from twin.config import config_from_dict
from twin.sim.config import SceneConfig, WorldConfig
from twin.sim.determinism import check_determinism
from twin.sim.motions import close_grasp, press_and_sweep
from twin.sim.objects import list_objects
from twin.sim.world import SimulationDiverged, World

OBJECTS = list_objects()


@pytest.fixture(scope="module")
def world():
    w = World()
    yield w
    w.close()


def test_api_and_default_scene(world: World):
    world.reset()
    assert world.substeps_per_tick == 12 and world.physics_hz == 240 and world.control_hz == 20
    assert world.link_index["palm_link"] == -1 and world.joint_index.shape == (16,)
    assert world.object.spec.name == "corrugated_box" and not world.object.is_soft
    q, dq = world.joint_state()
    assert q.shape == dq.shape == (16,)
    ps = world.privileged_state()
    assert ps.object_pose.shape == (7,) and ps.table_pos_m.shape == (3,) and ps.object_nodes_m is None
    params = world.scene_params()
    assert params["object"] == "corrugated_box" and abs(params["yaw_deg"] - 90) <= 3
    t0 = world.time_s
    world.step_control()
    assert world.time_s == pytest.approx(t0 + 1 / 20)


def test_scene_toml_roundtrip():
    sc = config_from_dict(SceneConfig, {"object": "sponge", "yaw_deg": 45.0, "randomization": {"enabled": False}})
    assert sc.object == "sponge" and not sc.randomization.enabled


def test_pd_loop_tracks_without_chatter(world: World):
    world.reset(seed=0, scene=SceneConfig(randomization=config_from_dict(type(SceneConfig().randomization),
                                                                          {"enabled": False})))
    target = world.start_pose_rad.copy()
    target[[1, 5, 9]] = 0.5  # fingers above the object, free motion
    world.set_leader_targets(target)
    qs = []
    for _ in range(30):
        world.step_control()
        qs.append(world.joint_state()[0])
    qs = np.array(qs)
    assert np.isfinite(qs).all()
    assert np.abs(qs[-1, [1, 5, 9]] - 0.5).max() < 0.05
    assert qs[-10:].std(axis=0).max() < 1e-3  # settled, no chatter
    assert np.all(np.abs(world.last_torque_Nm) <= world.spec.torque_limit_Nm + 1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("obj", OBJECTS)
def test_stability_press_and_sweep(world: World, obj: str):
    """Every object x {45, 90, 135} deg x 3 seeds, 10 s of pressing and sweeping (World raises
    SimulationDiverged if a soft body explodes; it must not)."""
    cmds = press_and_sweep(world.spec, 10.0)
    for yaw in (45.0, 90.0, 135.0):
        for seed in (0, 1, 2):
            world.reset(seed=seed, scene=SceneConfig(object=obj, yaw_deg=yaw))
            worst_pen, vols = 0.0, []
            for k, q in enumerate(cmds):
                world.set_leader_targets(q)
                world.step_control()
                if k % 4 == 0:
                    s = world.state_vector()
                    assert np.isfinite(s).all(), f"{obj} {yaw} seed {seed}: non-finite state at tick {k}"
                    worst_pen = max(worst_pen, world.penetration_m())
                    if world.object.is_soft:
                        vols.append(world.soft_volume_ratio())
            pose = world.object_pose()
            where = f"{obj} yaw {yaw} seed {seed}"
            assert np.isfinite(pose).all(), where
            assert -0.20 < pose[0] < 0.30 and abs(pose[1]) < 0.25 and -0.01 < pose[2] < 0.15, f"{where}: left workspace {pose[:3]}"
            assert worst_pen < 0.005, f"{where}: penetration {worst_pen * 1e3:.1f} mm"
            if vols:
                assert 0.7 < min(vols) and max(vols) < 1.3, f"{where}: volume ratio {min(vols):.2f}..{max(vols):.2f}"


@pytest.mark.slow
@pytest.mark.parametrize("obj", OBJECTS)
def test_determinism_every_object(obj: str):
    from twin.hand import load_hand

    cmds = press_and_sweep(load_hand(), 1.5)
    rep = check_determinism(SceneConfig(object=obj, yaw_deg=68.0), seed=3, commands=cmds, fresh_worlds=(obj == "sponge"))
    assert rep.identical, rep


def test_retract_resting_object_falls(world: World):
    world.reset(seed=0, scene=SceneConfig(object="stuffed_dice"))
    z0 = world.object_pose()[2]
    assert not world.table_retracted
    world.retract_table()
    assert world.table_retracted
    for _ in range(40):
        world.step_control()
    assert world.table_position()[2] < -0.25
    assert world.object_pose()[2] < z0 - 0.2


@pytest.mark.slow
def test_retract_held_object_stays(world: World):
    world.reset(seed=0, scene=SceneConfig(object="cup", object_distance_m=0.06))
    for q in close_grasp(world.spec, 2.0, start_rad=world.start_pose_rad):
        world.set_leader_targets(q)
        world.step_control()
    for _ in range(10):
        world.step_control()
    z0 = world.object_pose()[2]
    assert len(world.contacts()) > 0
    world.retract_table()
    for _ in range(40):
        world.step_control()
    assert world.table_position()[2] < -0.25
    assert world.object_pose()[2] > z0 - 0.02


def test_soft_object_state(world: World):
    world.reset(seed=0, scene=SceneConfig(object="sponge"))
    assert world.object.is_soft
    nodes = world.soft_nodes()
    faces = world.object.spec.render_faces()
    assert nodes.shape == (len(world.object.spec.tet_mesh().nodes), 3) and faces.max() < len(nodes)
    ps = world.privileged_state()
    assert ps.object_nodes_m.shape == nodes.shape
    assert abs(world.soft_volume_ratio() - 1.0) < 0.05
    assert "mu_Pa" in world.scene_params()


def test_soft_substeps_engine_setting(world: World):
    """Soft scenes sub-step the engine (numSubSteps), rigid scenes do not, also after a soft scene;
    the public rates stay 240 / 20 Hz."""
    import pybullet as p

    world.reset(seed=0, scene=SceneConfig(object="sponge"))
    assert p.getPhysicsEngineParameters(physicsClientId=world.client_id)["numSubSteps"] == world.config.soft_substeps >= 2
    assert world.physics_hz == 240 and world.substeps_per_tick == 12
    world.reset(seed=0, scene=SceneConfig(object="corrugated_box"))
    assert p.getPhysicsEngineParameters(physicsClientId=world.client_id)["numSubSteps"] == 0


def test_divergence_is_reported():
    """A soft body beyond the divergence limit raises SimulationDiverged naming object, seed and time."""
    with World(WorldConfig(divergence_limit_m=0.05)) as w:  # the 0.1 m sponge is "too spread"
        w.reset(seed=7, scene=SceneConfig(object="sponge"))
        with pytest.raises(SimulationDiverged) as exc:
            w.step_control()
        e = exc.value
        assert e.object_name == "sponge" and e.seed == 7 and e.time_s == pytest.approx(0.05)
        assert "sponge" in str(e) and "seed 7" in str(e) and "0.05" in str(e)
        w.reset(seed=7, scene=SceneConfig(object="corrugated_box"))
        w.step_control()  # rigid objects are not checked


def test_single_engine_step_reproduces_the_old_blow_up():
    """Without sub-stepping (the old setting) the long sponge explodes on its first press; the World
    reports it as SimulationDiverged instead of running on with nodes at 1e6 m."""
    with World(WorldConfig(soft_substeps=1)) as w:
        cmds = press_and_sweep(w.spec, 2.0)
        w.reset(seed=0, scene=SceneConfig(object="long_sponge", yaw_deg=45.0))
        with pytest.raises(SimulationDiverged, match="long_sponge"):
            for q in cmds:
                w.set_leader_targets(q)
                w.step_control()
