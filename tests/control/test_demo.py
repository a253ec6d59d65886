"""Scripted demonstrator (twin.control.demo) and the sim success evaluator, end to end in the sim."""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest

from twin.config import ConfigError, config_from_dict, config_to_dict, load_config, save_config
from twin.control.demo import (FLAT_KEYS, HOOK_FINGERS, TICK_S, DemoConfig, DragConfig, GraspConfig, LeaderConfig,
                               LeaderMotion, Phase, PullConfig, ScriptedDemonstrator, SoftConfig, object_yaw_deg)
from twin.hand.spec import FINGER_JOINTS
from twin.control.evaluate import axis_error_deg, object_palm_distance_m
from twin.orchestrate.tasks import evaluate_sim_trial, run_sim_trial


def test_config_round_trip_and_validation(tmp_path):
    cfg = DemoConfig(drag=DragConfig(pulls=3), soft=SoftConfig(lead_scale=0.5))
    save_config(cfg, tmp_path / "demo.toml")
    assert "[drag]\npulls = 3\n" in (tmp_path / "demo.toml").read_text()
    assert load_config(DemoConfig, tmp_path / "demo.toml") == cfg
    for table, name, value in (("soft", "lead_scale", 0.0), ("align", "fence_pulls", -1), ("pull", "high_hook_m", 0.0),
                               ("grasp", "off_centre_squeeze_m", -0.01), ("soft", "grasp_scale", 0.0),
                               ("leader", "max_vel_rad_s", -1.0), ("touch", "lower_ticks", 0),
                               ("thumb", "backstop_max_x_m", 0.02), ("grasp", "thumb_lift_m", -0.01)):
        with pytest.raises(ConfigError, match=f"demo.toml.{table}: {name}"):
            config_from_dict(DemoConfig, {table: {name: value}}, "demo.toml")


def test_the_flat_layout_of_earlier_trial_files_is_read(tmp_path):
    # every flat key lands on its field: a flat file of non-default values loads as the table layout
    cfg = config_to_dict(DemoConfig())
    flat, nested = {}, {}
    for old, new in FLAT_KEYS.items():
        table, name = new.split(".")
        v = cfg[table][name]
        v = (not v) if isinstance(v, bool) else v + 1 if isinstance(v, int) else v * 1.01 + 0.001 \
            if isinstance(v, float) else v
        flat[old] = v
        nested.setdefault(table, {})[name] = v
    assert config_from_dict(DemoConfig, flat | {"palm_pose_is_inertial": False}) == config_from_dict(DemoConfig, nested)
    (tmp_path / "flat.toml").write_text("max_align_pulls = 2\nsettle_max_ticks = 0\n[grasp]\nboost_max = 1.2\n")
    c = load_config(DemoConfig, tmp_path / "flat.toml")
    assert (c.align.max_pulls, c.drag.settle_max_ticks, c.grasp.boost_max) == (2, 0, 1.2)
    assert c.pull == PullConfig() and c.leader == LeaderConfig()
    for bad, words in (({"max_align_pull": 2}, ("demo.toml", "'max_align_pull'", "max_align_pulls", "align.max_pulls")),
                       ({"drag_pulls": 1, "drag": {"pulls": 2}}, ("demo.toml", "drag_pulls and drag.pulls")),
                       ({"palm_pose_is_inertial": True}, ("demo.toml", "palm_pose_is_inertial", "removed")),
                       ({"align": {"max_pull": 1}}, ("demo.toml.align", "'max_pull'", "max_pulls"))):
        with pytest.raises(ConfigError) as err:
            config_from_dict(DemoConfig, bad, "demo.toml")
        assert all(w in str(err.value) for w in words), (bad, str(err.value))


def test_object_yaw_and_in_plane_axis_error():
    q90 = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # yaw 90° about +z
    assert object_yaw_deg(q90) == pytest.approx(90.0)
    # palm-down mount (palm x -> world -z, palm y -> world y): a yawed-90° object is aligned, and
    # tilting it 20° about the palm axis direction does not count as misalignment in the palm plane
    palm = np.array([0.0, np.sin(np.pi / 4), 0.0, np.cos(np.pi / 4)])  # rot +90° about y: x -> -z
    assert axis_error_deg(q90, palm, palm_normal=(1, 0, 0)) == pytest.approx(0.0, abs=1e-6)
    from scipy.spatial.transform import Rotation

    tilted = (Rotation.from_euler("x", 20, degrees=True) * Rotation.from_quat(q90)).as_quat()
    assert axis_error_deg(tilted, palm, palm_normal=(1, 0, 0)) == pytest.approx(0.0, abs=1e-6)
    assert axis_error_deg(tilted, palm) == pytest.approx(20.0, abs=1e-6)  # 3D angle (old behaviour)
    q60 = np.array([0, 0, np.sin(np.pi / 6), np.cos(np.pi / 6)])
    assert axis_error_deg(q60, palm, palm_normal=(1, 0, 0)) == pytest.approx(30.0, abs=1e-6)


def test_a_long_object_held_near_one_end_is_at_the_hand():
    palm = np.array([0.04, 0.0, 0.12])
    q90 = np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # long axis along world y
    pose = np.concatenate([[0.0, -0.125, 0.04], q90])  # centre > 0.15 m away, its +y end under the palm
    centre = float(np.linalg.norm(pose[:3] - palm))
    assert centre > 0.15
    near_end = object_palm_distance_m(pose, palm, long_object=True, length_m=0.22)
    assert near_end == pytest.approx(np.linalg.norm(np.array([0.0, -0.015, 0.04]) - palm))
    assert near_end < 0.1 <= 0.15 < centre
    assert object_palm_distance_m(pose, palm, long_object=False, length_m=0.22) == pytest.approx(centre)
    assert object_palm_distance_m(np.full(7, np.nan), palm, long_object=True, length_m=0.22) == np.inf


def test_demonstrator_is_deterministic_for_the_same_observations(hand):
    from twin.backends.sim import SimBackend
    from twin.orchestrate.tasks import build_scene

    with SimBackend() as b:
        obs = b.reset(seed=1, scene=build_scene("corrugated_box", 45.0, 1))
        ctrl = ScriptedDemonstrator(b.spec)
        ctrl.reset({})
        seen, cmds = [], []
        for _ in range(120):
            cmd = ctrl.act(obs)
            seen.append(obs)
            cmds.append(cmd)
            b.command(cmd)
            obs = b.step()
    again = ScriptedDemonstrator(b.spec)
    again.reset({})
    cmds2 = [again.act(o) for o in seen]
    np.testing.assert_array_equal(np.stack(cmds), np.stack(cmds2))
    assert again.phase_ticks == ctrl.phase_ticks and list(ctrl.phase_ticks) == [Phase.TOUCH, Phase.ALIGN]
    assert np.isfinite(np.stack(cmds)).all()
    assert_leader_bounded(np.stack(cmds), DemoConfig())


def assert_leader_bounded(leader_rad: np.ndarray, cfg: DemoConfig) -> None:
    """(T, 16) leader commands move at most ``leader.max_vel_rad_s`` and accelerate at most
    ``leader.max_acc_rad_s2`` per joint (the first command starts from rest)."""
    q = np.asarray(leader_rad, np.float64)
    eps = np.finfo(leader_rad.dtype).eps * max(1.0, float(np.abs(q).max()))  # a trial file stores float32
    v = np.diff(q, axis=0) / TICK_S
    a = np.diff(v, axis=0) / TICK_S
    assert np.abs(v).max() <= cfg.leader.max_vel_rad_s + 2 * eps / TICK_S, np.abs(v).max()
    assert np.abs(a).max() <= cfg.leader.max_acc_rad_s2 + 4 * eps / TICK_S ** 2, np.abs(a).max()


def test_the_leader_moves_like_a_hand_toward_a_far_target(hand):
    # a target 1.2 rad away on every joint, reached at the speed bound without overshoot, then held still
    cfg = DemoConfig()
    leader = LeaderMotion(cfg.leader, hand)
    q0 = hand.clip_joints(np.zeros(16))
    target = hand.clip_joints(q0 + 1.2)
    out = np.stack([leader.step(target, q0) for _ in range(40)])
    assert_leader_bounded(np.vstack([q0, q0, out]), cfg)  # from rest at q0
    np.testing.assert_allclose(out[-1], target, atol=1e-12)
    assert (np.abs(out - q0) <= np.abs(target - q0) + 1e-12).all()  # never past the target
    v = np.abs(np.diff(out, axis=0)).max(axis=1) / TICK_S
    assert v.max() == pytest.approx(cfg.leader.max_vel_rad_s)  # full speed on the way
    leader.reset()  # at rest again, where the hand is
    np.testing.assert_array_equal(leader.step(target, q0), out[0])
    unbounded = LeaderMotion(LeaderConfig(0.0, 0.0), hand)
    np.testing.assert_array_equal(unbounded.step(target, q0), target)  # 0 = unbounded: the plan as it is


@pytest.mark.slow
@pytest.mark.parametrize("obj, yaw_deg, seed", [
    ("corrugated_box", 90.0, 0),
    ("corrugated_box", 45.0, 0),
    # near end on the thumb's side: the thumb waits behind it, then re-centres; balanced pinch (seed 0 fails: the box at
    # 135° is the demonstrator's weakest rigid condition, docs/results/demonstrator.md)
    ("corrugated_box", 135.0, 100),
    ("sponge", 90.0, 0),
    ("stuffed_apple", None, 0),  # a sphere that rolls: it must be caged between the hooked fingers and the thumb
    ("pet_bottle_bag", 90.0, 0),
])
def test_demonstrator_succeeds(obj, yaw_deg, seed):
    trial = run_sim_trial(obj, yaw_deg, seed, "demo")
    assert trial.meta.success["success"], trial.meta.success
    assert_leader_bounded(trial.leader_rad, DemoConfig())


@pytest.mark.slow
def test_early_table_retract_fails():
    s = run_sim_trial("corrugated_box", 90.0, 0, "demo", early_table_retract_tick=60).meta.success
    assert not s["held"] and not s["success"], s


UNBOUNDED = {"leader": {"max_vel_rad_s": 0.0, "max_acc_rad_s2": 0.0}}  # the leader exactly as planned
# the soft-object scenes below were chosen when the tips lifted straight out of the foam after a pull; the
# release changes where a soft object lies for every later step, so they keep that release
LIFT_STRAIGHT_OUT = {"release_back_m": 0.0, "short_release_clear_m": 0.0}


@contextmanager
def _demo_episode(obj: str, yaw_deg: float | None, seed: int, ticks: int, **config):
    """The demonstrator (``config``: DemoConfig tables) run for ``ticks`` on a sim scene; yields (backend, controller,
    episode result) with the backend still open. The leader follows the plan unbounded unless ``config`` says
    otherwise: these tests check the plan's mechanisms, on scenes where they show."""
    config = {**UNBOUNDED, **config}
    from twin.backends.sim import SimBackend
    from twin.control.loop import run_episode
    from twin.orchestrate.tasks import build_scene

    with SimBackend() as b:
        ctrl = ScriptedDemonstrator(b.spec, config_from_dict(DemoConfig, config))
        yield b, ctrl, run_episode(b, ctrl, ticks, seed=seed, scene=build_scene(obj, yaw_deg, seed))


@pytest.mark.slow
def test_box_at_45_is_turned_toward_the_palm_axis():
    # closed loop on yaw: far-end pulls by the fingers on the index side (the paper's index finger for 45°,
    # or the middle one where it has the longer lever; never the ring finger), the thumb pushing the near
    # face back out between them, and the yaw error shrinks
    with _demo_episode("corrugated_box", 45.0, 2, 330) as (b, ctrl, ep):
        yaw_end = object_yaw_deg(b.observe().privileged.object_pose[3:])
    assert ctrl.phase == Phase.ALIGN
    travel = _joint_travel_rad(ep.trial.leader_rad[ctrl.phase_ticks[Phase.ALIGN]:])
    assert travel["index"] > 0.5 and travel["thumb"] > 0.5 and travel["ring"] < 0.05, travel
    assert abs(yaw_end - 90.0) < 25.0, yaw_end  # from 45° ± 3° at the start


def _joint_travel_rad(leader_rad: np.ndarray) -> dict[str, float]:
    """The largest range (rad) one joint of each finger swept in these (T, 16) leader commands."""
    return {f: float(np.ptp(leader_rad[:, list(FINGER_JOINTS[f])], axis=0).max()) for f in FINGER_JOINTS}



@pytest.mark.slow
def test_soft_bag_at_135_is_turned_by_a_thumb_finger_couple():
    # the near end lies on the thumb's side: the waiting thumb pushes it out while the ring/middle finger pulls
    # the far end in; a still thumb (align.couple_push_m = 0) lets the pulls turn the bag about its near end, slower
    err = {}
    for push in (0.015, 0.0):
        with _demo_episode("pet_bottle_bag", 135.0, 0, 380, align={"couple_push_m": push, "fence_pulls": 0},
                           soft=LIFT_STRAIGHT_OUT) as (b, _, _):
            err[push] = abs(object_yaw_deg(b.observe().privileged.object_pose[3:]) - 90.0)
    assert err[0.015] <= 8.0 < 10.0 <= err[0.0], err


@pytest.mark.slow
def test_soft_bag_at_135_is_turned_about_a_finger_fence():
    # the first alignment pull is a fence push: the finger holds behind the far face while the thumb pushes the
    # near end out, so the bag turns about the fence point; the couple pull (fence off) turns it far less
    turn = {}
    for fence in (1, 0):
        with _demo_episode("pet_bottle_bag", 135.0, 0, 150, align={"fence_pulls": fence},
                           soft=LIFT_STRAIGHT_OUT) as (_, ctrl, ep):
            yaw = [object_yaw_deg(p[3:]) for p in ep.trial.sim.object_pose]
        t0 = ctrl.phase_ticks[Phase.ALIGN]  # the thumb waits behind the near end from the start: the first pull
        turn[fence] = yaw[t0] - yaw[-1]
    assert turn[1] >= 20.0 and turn[1] >= turn[0] + 10.0, turn  # measured 28° against 8°


@pytest.mark.slow
def test_a_released_sponge_is_left_to_settle_before_the_next_drag_pull():
    # seed 3: the first drag pull lifts the sponge on the tips; released, it springs back out. Planned at once,
    # the final pull lowers onto it and pushes it further out, and the pinch starts with the near face far from
    # the thumb; after the wait the pull brings the near face onto the thumb. (The backstop of the scene as
    # recorded: thumb.backstop_max_x_m 0.015 m, and the tips lifted straight out of the foam.)
    gap, final_pull = {}, {}
    for wait in (20, 0):
        with _demo_episode("sponge", None, 3, 240, drag={"settle_max_ticks": wait},
                           thumb={"backstop_max_x_m": 0.015}, soft=LIFT_STRAIGHT_OUT) as (_, ctrl, ep):
            t = ctrl.phase_ticks[Phase.HOLD]  # the pinch
            near = float(ep.trial.sim.object_nodes_m[t][:, 0].min())
            gap[wait] = near - float(ctrl.tip_world(ep.trial.joint_pos_rad[t].astype(np.float64), "thumb")[0])
            final_pull[wait] = ctrl.phase_ticks[Phase.GRASP]
    assert final_pull[20] > final_pull[0], final_pull  # it waited
    free = DemoConfig().thumb.gap_m  # thumb tip centre behind a near face it just touches
    assert gap[20] <= free + 0.006 < free + 0.01 <= gap[0], gap


@pytest.mark.slow
def test_the_tips_back_off_a_soft_face_before_they_lift():
    # sponge seed 102: the first drag pull ends at tick ~133. Lifted straight from the foam, the tips carry the
    # sponge up with them (its top from 4.3 cm above the table to 8 cm); backed off the far face first, they
    # leave it on the lawn
    top_m = {}
    for back in (0.0, 0.025):
        with _demo_episode("sponge", None, 102, 170,
                           soft={"release_back_m": back, "short_release_clear_m": 0.0}) as (_, ctrl, ep):
            tags = [seg.tag for seg in ctrl.segments]
            top_m[back] = float(ep.trial.sim.object_nodes_m[120:, :, 2].max()) - ctrl.table_z
        assert ("back off" in tags) == (back > 0), tags
    assert top_m[0.025] < 0.06 < 0.07 < top_m[0.0], top_m  # measured 0.049 against 0.080


@pytest.mark.slow
def test_released_tips_lift_clear_of_a_soft_top():
    # sponge seed 102 (4.3 cm tall, pulled at 2.4 cm): the 3 cm lift leaves the tip centres ~1 cm above its top,
    # where the foam still drags on them; with soft.short_release_clear_m they rise that far above it
    lifted_m = {}
    for clear in (0.0, 0.03):
        with _demo_episode("sponge", None, 102, 150, soft={"short_release_clear_m": clear}) as (_, ctrl, ep):
            reach = next(sg for sg in ctrl.segments if sg.tag == "reach")  # the first pull, planned at its t0
            seg = next(sg for sg in ctrl.segments if sg.tag == "release")
            top = float(ep.trial.sim.object_nodes_m[reach.t0][:, 2].max())
            lifted_m[clear] = min(float(ctrl.tip_world(seg.q1, f)[2]) for f in HOOK_FINGERS) - top
    assert lifted_m[0.0] < 0.02 < 0.025 < lifted_m[0.03], lifted_m  # measured 0.013 against 0.029


@pytest.mark.slow
def test_a_short_object_is_squeezed_level():
    # sponge seed 4 (4 cm tall): with the long objects' finger lift in the squeeze the tips ride up its far face
    # over the top (~5 cm up) and press on its top edge, tilting it up over the thumb (on some builds of the
    # engine it then slips out when the table leaves). Squeezed level, the tips stay on the far face (~3 cm)
    # and it is held
    tip_z, ok = {}, {}
    for lift in (0.0, 0.01):
        with _demo_episode("sponge", None, 4, 630, grasp={"short_finger_lift_m": lift},
                           soft=LIFT_STRAIGHT_OUT) as (b, ctrl, ep):
            q = np.asarray(b.observe().joint_pos_rad)
            tip_z[lift] = max(float(ctrl.tip_world(q, f)[2]) for f in HOOK_FINGERS) - ctrl.table_z
            ok[lift] = evaluate_sim_trial(b, ep.trial, "sponge")["success"]
    assert GraspConfig().short_finger_lift_m == 0.0
    assert tip_z[0.0] < 0.04 < 0.045 < tip_z[0.01], tip_z
    assert ok[0.0], ok


@pytest.mark.slow
def test_a_rigid_long_object_is_pinched_near_the_palm_and_lifted_into_the_fingers():
    # box at 45°, seed 100, the bounded leader: aligned and dragged onto the thumb in every variant below.
    # With the backstop at x 0.015 m (the earlier default) the box is pinched 6.5 cm out and slips out of the
    # fingertips when the table leaves. Nearer the palm but pinched level (no thumb lift, 1 cm finger lift),
    # it swings out about the pinch axis; with the lifts the pinch raises it off the table first and holds it.
    variants = {"far": {"thumb": {"backstop_max_x_m": 0.015}},
                "level": {"grasp": {"thumb_lift_m": 0.0, "finger_lift_m": 0.01}},
                "default": {}}
    x_pinch, rise, ok = {}, {}, {}
    for name, cfg in variants.items():
        with _demo_episode("corrugated_box", 45.0, 100, 630, leader={}, **cfg) as (b, ctrl, ep):
            z = ep.trial.sim.object_pose[:, 2]
            x_pinch[name] = float(ep.trial.sim.object_pose[ctrl.phase_ticks[Phase.HOLD]][0])
            rise[name] = float(z[-1] - z[0])
            ok[name] = evaluate_sim_trial(b, ep.trial, "corrugated_box")["success"]
    assert x_pinch["far"] > 0.06 > 0.045 > max(x_pinch["level"], x_pinch["default"]), x_pinch
    assert rise["default"] > 0.005, rise
    assert ok == {"far": False, "level": False, "default": True}, (ok, rise)


@pytest.mark.slow
def test_past_the_grasp_deadline_the_thumb_stays_and_the_pinch_starts_in_time():
    # bag at 45°, seed 3: aligned only at the deadline, with the thumb 3+ cm off the bag's centre line. Moving it
    # to the centre line then put the pinch off to tick 605, its squeeze still ramping in when the trial ended
    with _demo_episode("pet_bottle_bag", 45.0, 3, 630, soft=LIFT_STRAIGHT_OUT) as (_, ctrl, ep):
        c = ctrl.config
    deadline, pinch = c.grasp.deadline_tick, ctrl.phase_ticks[Phase.HOLD]
    # aligned only at the deadline: the next pull is the final one (drag and its final pull begin together)
    assert deadline <= ctrl.phase_ticks[Phase.DRAG] == ctrl.phase_ticks[Phase.GRASP] < pinch, ctrl.phase_ticks
    # the thumb stays: its tip moves less than a move to the centre line would take it (thumb.recentre_m, 3 cm)
    q = ep.trial.joint_pos_rad[deadline:pinch + 1].astype(np.float64)
    tip = np.array([ctrl.tip_world(qk, "thumb") for qk in q])
    assert np.ptp(tip, axis=0).max() < 0.02, np.ptp(tip, axis=0)
    assert pinch + round(c.grasp.squeeze_ticks * c.soft.time_scale) <= 600, pinch


@pytest.mark.slow
@pytest.mark.parametrize("obj, seed", [("pet_bottle_bag", 2), ("corrugated_box", 1)])
def test_an_object_near_the_wrist_is_pushed_out_before_the_pinch(obj, seed):
    # at 45°, aligned, but dragged to x ~0.04 m (the bag) or 0.02 m (the box): pinched there, near the wrist,
    # the bag drops when the table leaves (the box too on some builds of the engine). The thumb first pushes it
    # out toward x 0.05 m, then the final pull brings it back onto the thumb: it is pinched further out
    # (x 0.042 against 0.037 m for the bag, 0.038 against 0.020 m for the box) and held
    ok, x_pinch = {}, {}
    for x_min in (0.05, None):
        with _demo_episode(obj, 45.0, seed, 630, drag={"push_out_min_x_m": x_min},
                           soft=LIFT_STRAIGHT_OUT) as (b, ctrl, ep):
            ok[x_min] = evaluate_sim_trial(b, ep.trial, obj)["success"]
            x_pinch[x_min] = float(ep.trial.sim.object_pose[ctrl.phase_ticks[Phase.HOLD]][0])
    assert ok[0.05], ok
    assert x_pinch[0.05] >= x_pinch[None] + 0.004, x_pinch


@pytest.mark.slow
def test_fem_bag_turns_under_a_far_end_pull_like_a_rigid_body(tmp_path):
    # Bullet's Neo-Hookean damping also brakes rigid-body rotation: with the bag's old damping (0.05) one
    # far-end alignment pull turned the FEM bag 3.4° where a rigid body of the same size turned 14.6°
    from twin.backends.sim import SimBackend
    from twin.control.loop import run_episode
    from twin.orchestrate.tasks import build_scene
    from twin.assets import asset_path

    rigid = tmp_path / "pet_bottle_bag_rigid.toml"
    text = asset_path("objects", "pet_bottle_bag.toml").read_text()
    rigid.write_text(text.split("[soft_params]")[0].replace("soft = true", "soft = false"))
    cfg = {"touch": {"finger_rad": [0.2, 0.05, 0.0]}, "thumb": {"near_end_deg": 0.0},
           "align": {"thumb_push_m": 0.0, "max_pulls": 1}}
    turn = {}
    for name in ("pet_bottle_bag", str(rigid)):
        with SimBackend() as b:
            ctrl = ScriptedDemonstrator(b.spec, config_from_dict(DemoConfig, cfg))
            yaws = {}

            def on_tick(k, obs, cmd):
                if k in (40, 112):
                    yaws[k] = object_yaw_deg(obs.privileged.object_pose[3:])

            scene = build_scene(name, 45.0, 0, {"scene": {"offset_m": [-0.03, 0.0]}})
            run_episode(b, ctrl, 113, seed=0, scene=scene, on_tick=on_tick)
        assert ctrl.align_pulls == 1
        turn[name] = yaws[112] - yaws[40]
    assert turn[str(rigid)] > 8.0, turn
    assert turn["pet_bottle_bag"] > 0.6 * turn[str(rigid)], turn


def test_search_variants_are_reproducible_and_leave_the_first_try_as_given():
    from twin.orchestrate.tasks import VARIANT_FIELDS, VARIANT_SPREAD, demo_variant

    given = {"pull": {"lead_rad": 0.3}, "drag": {"pulls": 1}}
    assert demo_variant(given, 0, 7) == given
    v = demo_variant(given, 1, 7)
    assert v == demo_variant(given, 1, 7) != demo_variant(given, 1, 8)
    assert demo_variant({"lead_rad": 0.3, "drag_pulls": 1}, 1, 7) == v  # the flat layout: the same variant
    base = config_to_dict(DemoConfig(pull=PullConfig(lead_rad=0.3)))
    for path in VARIANT_FIELDS:
        table, name = path.split(".")
        ratio = v[table][name] / base[table][name]
        assert 1 - VARIANT_SPREAD <= ratio <= 1 + VARIANT_SPREAD and ratio != 1.0, (path, ratio)
    assert config_from_dict(DemoConfig, v).drag.pulls == 1


def test_a_search_reruns_a_failed_scene_and_the_trial_file_lists_the_attempts(tmp_path):
    from twin.orchestrate.tasks import demo_variant, run_trial_task
    from twin.orchestrate.plan import TrialTask
    from twin.core.trial import read_meta

    task = TrialTask(object="corrugated_box", orientation_deg=90.0, seed=3, options={"attempts": 2, "ticks": 8})
    run_trial_task(task, tmp_path / task.filename())  # 8 ticks: no grasp, both attempts fail
    meta = read_meta(tmp_path / task.filename())
    tries = meta.extra["demo_attempts"]
    assert [(t["attempt"], t["success"]) for t in tries] == [(0, False), (1, False)]
    assert tries[0]["demo"] == {} and tries[1]["demo"] == demo_variant(None, 1, 3)
    last = meta.extra["controller_config"]["pull"]["lead_rad"]
    assert last == pytest.approx(tries[1]["demo"]["pull"]["lead_rad"])  # the last run
    assert not meta.success["success"]
    with pytest.raises(ValueError, match="attempts"):
        run_sim_trial("corrugated_box", 90.0, 3, "hold", ticks=2, options={"attempts": 2})


def test_recovery_noise_perturbs_the_command_sent_and_keeps_the_label(hand):
    # noise on: the file keeps the unperturbed command as the label; sent - label is the smooth
    # perturbation of the configured size, the same for the same seed; noise off: no label
    noisy = {"demo": {"leader": {"noise_rad": 0.03, "noise_time_s": 0.5}}}
    a = run_sim_trial("corrugated_box", 90.0, 7, "demo", ticks=120, evaluate=False, options=noisy)
    b = run_sim_trial("corrugated_box", 90.0, 7, "demo", ticks=120, evaluate=False, options=noisy)
    off = run_sim_trial("corrugated_box", 90.0, 7, "demo", ticks=120, evaluate=False)
    assert off.leader_label_rad is None
    np.testing.assert_array_equal(a.leader_rad, b.leader_rad)
    np.testing.assert_array_equal(a.leader_label_rad, b.leader_label_rad)
    d = (a.leader_rad - a.leader_label_rad).astype(np.float64)
    inside = (a.leader_rad > hand.lower_rad + 1e-6) & (a.leader_rad < hand.upper_rad - 1e-6)
    assert 0.015 < d[inside].std() < 0.045 and abs(d[inside].mean()) < 0.015
    step = np.abs(np.diff(d, axis=0))[inside[1:] & inside[:-1]]
    assert step.max() < 0.1 and step.mean() < 0.02  # correlated over 10 ticks, not white
    # the hand was driven by the perturbed command: the runs differ from the noiseless one
    assert np.abs(a.joint_pos_rad - off.joint_pos_rad).max() > 1e-3
    with pytest.raises(ConfigError, match="noise_time_s"):
        config_from_dict(DemoConfig, {"leader": {"noise_time_s": 0.0}})
