"""Scripted demonstrator: the paper's human dragging strategy (Sec. IV-A) as a sim controller.

A stand-in for the glove teleoperator. It reads privileged sim state (object pose, size, softness,
FEM nodes) the way the human reads the scene with their eyes, and outputs (16,) LEADER joint
targets in rad; the host PD law (kp 4000 / 1200) turns the leader-follower offset into force.

Phases (20 Hz ticks; the whole trial is 630 ticks = 31.5 s):

1. ``touch``  - lower the index/middle/ring fingertips onto the object's top, hold briefly, and
   lift them again (the paper's "the hand touches the object by lowering its fingers ... then
   moves up"). The thumb stays swung out.
2. ``align``  - long objects only, closed loop on the object yaw: while |yaw - 90°| > tolerance
   (and at most ``align.max_pulls`` times) one finger reaches over the object along a straight
   tip path, hooks behind its far long face as near the far end as it can reach, and pulls
   perpendicular to the object's axis. The finger with the longest lever wins, ties going to the
   paper's choice (yaw < 90°: index, yaw > 90°: ring ("little"), near 90°: middle). A far-end pull
   turns the object about its near end, which sweeps it toward the palm; so after each pull the
   thumb pushes the near face back out (where it reaches: yaw < 90°), and when the near end lies on
   the thumb's side (yaw > 90°) the thumb waits behind it, placed there before the touch; for a soft
   object it also pushes that end out during each pull, a couple that turns the object about its
   centre (the soft bag, turned about its near end, ends under the palm). The first such pull on a
   soft object is a fence push (``align.fence_pulls``): the finger only holds behind the far face, stiffly,
   while the thumb pushes the near end out, so the object turns about the fence point; the pulls
   after it shorten with the remaining error (``align.fine_pull_deg``). An alignment pull for which no finger
   reaches behind the far face at ``pull.hook_height_m`` hooks higher (``pull.high_hook_m``), which reaches further.
3. ``drag``   - once aligned, the thumb is lowered just behind the near face as a backstop, or nearer the
   wrist if the object lies further out (``thumb.backstop_max_x_m``: pinched further out, it slips out of
   the fingertips; a thumb that waited behind the near end first moves to the object's centre line); index + middle + ring
   hook the far face together and pull the object onto it (``drag.pulls`` at most; none if it is
   already there; the final, hooking one starts by ``grasp.deadline_tick``); the three tips form a
   straight edge that squares the face. A soft object is first left to come to rest: released, it
   springs back, and a pull planned on where it was lands on it. One dragged too near the wrist is
   pushed back out by the thumb before the final pull (pinched there, the bag dropped).
4. ``grasp``  - a pinch: the fingers stay hooked behind the far face, the thumb behind the near
   face, and both get a leader overshoot past the faces (the PD law turns it into squeeze force),
   held to the end of the trial. On a long object the finger squeezes are scaled so that their
   pull acts on the thumb's line (an off-centre pinch is a couple that turns the object), and they
   also lift (its overhang would sag); on a rigid one the thumb lifts too, so the pinch raises the
   object into the fingers before the table leaves (pinched level, a box swung out about the pinch
   axis). A short object is squeezed level (with the lift the tips ride up over its top and tilt it
   up over the thumb).

The thumb hangs below the palm: swung in high, its distal link passes ~3 cm below its tip, over
the top of a tall object. So behind a near end, for tall objects and when it moves to the centre
line, it comes in low along a line behind the near face (``thumb.entry_low``).

Soft objects use a smaller leader lead while pulling (weaker force: ``soft.lead_scale``) and slower
motions (``soft.time_scale``), as in the paper ("the dataset for the petbottle bag was collected with
weak force"), but the full grasp squeeze (``soft.grasp_scale``, and a deeper finger overshoot,
``grasp.off_centre_squeeze_m`` for a long one pinched off its centre): "in all cases, the object is firmly
grasped by all fingers". After a pull on a soft object the tips first back off the face they pressed
(``soft.release_back_m``), then lift, clear of a short object's top (``soft.short_release_clear_m``):
lifted straight out of the foam, they carried the sponge up with them and the straightening fingers
threw it back out.

The leader moves as a person's hand in a data glove does (the paper's leader): whatever the plan asks,
each joint of the command moves at most ``leader.max_vel_rad_s`` (4 rad/s) and changes speed by at
most ``leader.max_acc_rad_s2`` (40 rad/s^2), braking to stop on its target. A plan's jumps (a pull's
lead, the squeeze) become ramps of a few ticks that a model can learn to predict.

Recovery demonstrations (``leader.noise_rad`` > 0, off by default): the command sent is the planned one
plus a smooth random perturbation (Ornstein-Uhlenbeck, ``leader.noise_time_s``, drawn from the scene's
seed), and ``label_rad`` keeps the unperturbed command, which the trial file stores as the imitation
target. The hand drifts off the plan and the demonstrator, reading the true state, brings it back: a
learner sees states off the demonstrated path and the command that recovers from them (noise
injection against compounding error, as in DART).

The settings are ``DemoConfig``, one table per phase or part: ``touch``, ``pull`` (one hooked pull, in the
align and drag phases alike), ``align``, ``thumb`` (the backstop and the pinch's opposing digit), ``drag``,
``grasp``, ``soft`` and ``leader``.

Deterministic: the output is a function of the observation sequence and ``reset(info)`` only.
Never imports PyBullet.
"""
from __future__ import annotations

import difflib
import math
from collections import deque
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any

import numpy as np

from twin.core.observation import Observation
from twin.core.pose import quat_to_matrix
from twin.hand.kinematics import TIP_LINKS, kinematics
from twin.hand.spec import FINGER_JOINTS, HandSpec


class Phase(str, Enum):
    """The demonstrator's phases, in order (a short object goes from touch straight to drag)."""

    TOUCH = "touch"
    ALIGN = "align"
    DRAG = "drag"
    GRASP = "grasp"
    HOLD = "hold"


HOOK_FINGERS = ("index", "middle", "ring")  # the fingers that hook and pull; the thumb is the backstop
TICK_S = 0.05  # the demonstrator's tick (20 Hz); its timings are counted in these
NOISE_STREAM = 0x1EAD  # the leader perturbation's random stream, apart from the scene's own draws
THUMB_IK_SEEDS = ((1.0, 0.6, 0.8, 0.8), (1.3, 0.3, 0.5, 0.5))  # swung-in thumb poses (rad) that seed its IK


@dataclass
class TouchConfig:
    """Phase 1, ``[touch]``: lower the almost straight index/middle/ring fingers onto the object's top, hold,
    lift them again. Times in ticks (20 Hz)."""

    start_tick: int = 4                  # the fingers straighten over the first ticks, then the touch begins
    lower_ticks: int = 16
    hold_ticks: int = 8
    lift_ticks: int = 12
    finger_rad: tuple[float, float, float] = (0.95, 0.25, 0.15)  # joints 1..3 of each finger: the target the
                                         # lowered finger aims for (the object stops it)
    lead_rad: float = 0.05               # leader lead per joint while touching (light: ~0.17 Nm per joint)

    def validate(self) -> None:
        _at_least_one(self, ("lower_ticks", "hold_ticks", "lift_ticks"))


@dataclass
class PullConfig:
    """``[pull]``: one hooked pull, in the align and the drag phase alike: reach over the object, lower the
    tip behind its far face, pull, release. Times in ticks (20 Hz), lengths in m."""

    reach_ticks: int = 10                # straight finger -> above the hook point
    lower_ticks: int = 8                 # -> hook point behind the far face
    pull_ticks: int = 24                 # hook point -> pull end
    release_ticks: int = 10              # lift the tip and straighten again
    hook_clearance_m: float = 0.014      # hook point (fingertip frame origin) behind the far face
    hook_height_m: float = 0.03          # hook point above the table top
    height_frac: float = 0.6             # ... but at most this fraction of the object's height
    high_hook_m: float | None = 0.045    # an alignment pull for which no finger reaches behind the far face at
                                         # hook_height_m hooks this high instead (a finger reaches ~1.5 cm further at
                                         # 4.5 cm than at 3 cm; None = off); drag pulls keep hook_height_m
    high_hook_frac: float = 0.8          # ... but at most this fraction of the object's height
    approach_height_m: float = 0.03      # extra height above the hook point before lowering onto it
    end_x_m: float = 0.035               # world x of the fingertip at the end of a drag pull, at the latest
    object_stop_x_m: float = 0.015       # without a waiting thumb, a drag pull ends when the object's near (-x)
                                         # side would be here (world x)
    max_reach_error_m: float = 0.006     # IK residual above which a point is out of reach (fingers and thumb)
    lead_rad: float = 0.35               # max leader-follower lead per joint while pulling (hard)

    def validate(self) -> None:
        _at_least_one(self, ("reach_ticks", "lower_ticks", "pull_ticks", "release_ticks"))
        if self.lead_rad <= 0:
            raise ValueError("lead_rad must be > 0")
        if self.high_hook_m is not None and (self.high_hook_m <= 0 or not 0 < self.high_hook_frac <= 1):
            raise ValueError("high_hook_m must be > 0 (or None) and high_hook_frac in (0, 1]")


@dataclass
class AlignConfig:
    """Phase 2, ``[align]`` (long objects): far-end pulls that turn the object's axis toward 90°, the thumb
    pushing its near face back out after each; on a soft object the thumb pushes the near end out during the
    pull (a couple) or, first, holds the finger as a fence. Angles in deg (yaw - 90°), lengths in m."""

    tol_deg: float = 6.0                 # aligned when |yaw - 90°| <= this
    middle_band_deg: float = 10.0        # |yaw - 90°| below this: the middle finger is the preferred puller
    max_pulls: int = 6
    pull_length_m: float = 0.04          # an alignment pull moves the hooked tip this far
    thumb_push_m: float = 0.035          # after a pull the thumb pushes the near face out this far, where it
                                         # reaches (0 = off)
    thumb_push_lever: tuple[float, float] = (0.3, 0.7)  # ... at this fraction of the half length from the centre
                                         # toward the near end (nearer the end, its side knocks the end face)
    thumb_push_lever_thumb_side: tuple[float, float] = (-0.1, 0.1)  # ... when the near end is on the thumb's
                                         # side (yaw > 90°)
    couple_push_m: float = 0.015         # soft object, thumb behind the near end: the thumb pushes that end this
                                         # far out (+x) during each pull (0 = a still stop)
    fence_pulls: int = 1                 # ... and in the first this many pulls the finger only holds behind the far
                                         # face (a fence, at the full rigid-object lead) while the thumb pushes the
                                         # near end out to fence_push_max_x_m: the object turns about the fence
                                         # point, not about its near end (0 = off)
    fence_push_max_x_m: float = 0.015    # ... world x, as far as the thumb reaches
    fence_pull_m: float = 0.01           # ... the fence finger pulls this far (presses the face)
    fine_pull_deg: float = 25.0          # after a fence pull, pulls shorten to pull_length_m x
                                         # min(1, |yaw - 90°| / this) (0 = off)
    stopped_pull_x: float = 1.0          # with the thumb behind the near end: 1 = pull along -x, 0 = along the
                                         # far face's inward normal

    def validate(self) -> None:
        if self.max_pulls < 0:
            raise ValueError("max_pulls must be >= 0")
        if not 0 < self.tol_deg < 45:
            raise ValueError("tol_deg must be in (0, 45)")
        if self.fence_pulls < 0 or self.fence_pull_m < 0 or self.fine_pull_deg < 0:
            raise ValueError("fence_pulls, fence_pull_m and fine_pull_deg must be >= 0")


@dataclass
class ThumbConfig:
    """``[thumb]``: the thumb as the backstop the drag pulls the object against and the pinch's opposing
    digit. Its tip waits ``gap_m`` behind the near face; it swings in high through ``via_m``, or low along
    a line behind the near face (it hangs below the palm: swung in high, its distal link passes ~3 cm below
    its tip). Lengths in m (world frame), times in ticks (20 Hz)."""

    near_end_first: bool = True          # near end on the thumb's side: the thumb takes its place behind it
                                         # before the touch (the touch draws the object in)
    near_end_deg: float = 20.0           # yaw - 90° at least this: the near end is on the thumb's side, and the
                                         # thumb waits behind it while the far-end pulls turn the object
    backstop_deg: float = 6.0            # the thumb comes in as the drag's backstop once |yaw - 90°| <= this
    above_ticks: int = 14                # start pose -> above the point behind the near face
    lower_ticks: int = 10                # -> down behind the near face
    heights_m: tuple[float, ...] = (0.03, 0.02)  # tip centre above the table top (tried in order; lower
                                         # reaches nearer the wrist)
    gap_m: float = 0.015                 # tip centre behind the near face (~ the tip radius + 3 mm)
    contact_m: float = 0.004             # a drag pull brings the near face this far past the free gap
    min_x_m: float = -0.015              # the tip reaches the lawn between these (world x)
    max_x_m: float = 0.015
    backstop_max_x_m: float = -0.005     # the backstop waits at most this far out (world x), so the drag brings
                                         # the object to ~4 cm from the palm centre, where the pinch holds it
                                         # (box at 45°, tuning seeds: backstop at 0.015, the pinch held 2 of 10)
    above_m: float = 0.045               # approach height above the waiting point
    via_m: tuple[float, float, float] = (-0.03, 0.09, 0.085)  # high point it swings in through (world)
    entry_low: bool = True               # behind the near end (yaw > 90°) or for a tall object it comes in low
                                         # from behind (else high: its links hang below the tip)
    low_entry_height_m: float = 0.055    # ... tall: the object's top more than this above the table
    entry_lift_m: float = 0.015          # ... this far above the waiting point
    entry_back_m: float = 0.03           # ... this far behind it (-x), where it reaches
    recentre_m: float = 0.03             # before the drag (until the grasp deadline), a waiting thumb this far off
                                         # the object's centre line moves to it
    clear_m: float = 0.03                # the tip passes at least this far above the object's top
    y_range_m: tuple[float, float] = (0.0, 0.09)  # where the thumb can oppose (world y; IK-checked)

    def validate(self) -> None:
        _at_least_one(self, ("above_ticks", "lower_ticks"))
        if not self.min_x_m <= self.backstop_max_x_m <= self.max_x_m:
            raise ValueError(f"backstop_max_x_m must lie in [min_x_m, max_x_m] = [{self.min_x_m}, {self.max_x_m}], "
                             f"got {self.backstop_max_x_m}")


@dataclass
class DragConfig:
    """Phase 3, ``[drag]``: hooked pulls of index + middle + ring draw the object onto the waiting thumb;
    a soft object is left to come to rest before each step, and one near the wrist is pushed back out
    before the final pull. Times in ticks (20 Hz), lengths in m."""

    pulls: int = 2                       # at most (the last one hooks for the pinch)
    skip_m: float = 0.01                 # near face this close to the thumb: the next pull is the final one
    settle_max_ticks: int = 20           # soft objects: before each step wait up to this long for the object to
                                         # come to rest (0 = off)
    settle_wait_ticks: int = 4           # ... in waits of this many ticks
    settle_move_m: float = 0.0015        # ... at rest: moved at most this far over one wait
    settle_lift_m: float = 0.004         # ... and at most this far above its starting height
    push_out_min_x_m: float | None = 0.05  # before the final pull the thumb pushes an object whose centre lies
                                         # nearer the wrist (world x) out to here, where it reaches (None = off)
    push_out_ticks: int = 10             # ... over this long

    def validate(self) -> None:
        if self.pulls < 0 or self.settle_max_ticks < 0:
            raise ValueError("pulls and settle_max_ticks must be >= 0")
        _at_least_one(self, ("settle_wait_ticks", "push_out_ticks"))


@dataclass
class GraspConfig:
    """Phase 4, ``[grasp]``: a pinch between the hooked fingers (far face) and the thumb (near face), each
    with a leader overshoot past its face that the PD law turns into squeeze force; held to the end of the
    trial. Times in ticks (20 Hz), lengths in m."""

    deadline_tick: int = 470             # the final (hooking) drag pull starts at the latest here
    squeeze_ticks: int = 10              # the squeeze ramps in over this
    finger_squeeze_m: float = 0.03       # leader overshoot of each hooked tip toward the palm (-x)
    finger_lift_m: float = 0.02          # ... and up, on a long rigid object (its overhang would sag)
    soft_finger_lift_m: float = 0.01     # ... on a long soft one, whose pinch gets no thumb lift (lifted more, the tips
                                         # ride up over the yielding bag's top)
    short_finger_lift_m: float = 0.0     # ... on a short object (level: lifted tips ride up over a low object's
                                         # top and tilt it up over the thumb)
    off_centre_squeeze_m: float = 0.04   # finger overshoot for a soft long object pinched off its centre (its
    off_centre_m: float = 0.025          # overhang sags and levers it out): the thumb's line this far (y) off it
    balance: bool = True                 # long objects: scale the finger squeezes so they pull on the thumb's line
    boost_max: float = 1.5               # ... a balancing finger squeezes up to this much more
    thumb_squeeze_m: float = 0.04        # leader overshoot of the thumb tip into the near face (+x)
    thumb_lift_m: float = 0.02           # ... and up, on a long rigid object: with the fingers' lift the pinch raises
                                         # it into the fingers before the table leaves (level, a box pinched by
                                         # fingertips on its far top edge swung out about the pinch axis)

    def validate(self) -> None:
        _at_least_one(self, ("squeeze_ticks",))
        if self.off_centre_squeeze_m < 0 or self.off_centre_m < 0:
            raise ValueError("off_centre_squeeze_m and off_centre_m must be >= 0")
        for name in ("finger_lift_m", "soft_finger_lift_m", "short_finger_lift_m", "thumb_lift_m"):
            if not getattr(self, name) >= 0:  # NaN fails too
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class SoftConfig:
    """``[soft]``: soft objects are dragged with weak force and slower, but firmly grasped (the paper: the
    petbottle bag's data "was collected with weak force", and "in all cases, the object is firmly grasped by
    all fingers"; a soft object yields, so the squeeze needs a deeper overshoot)."""

    lead_scale: float = 0.45             # every leader lead scaled by this (a fence pull's excepted)
    time_scale: float = 1.4              # pull, thumb and squeeze durations scaled by this
    grasp_scale: float = 1.6             # the grasp squeeze scaled by this
    release_back_m: float = 0.025        # after a pull each tip first backs off this far along the pull's reverse
                                         # (out of the face it pressed), then lifts: foam clings to a lifted tip
    short_release_clear_m: float = 0.03  # ... and lifts 3 cm or, on a short object, until the tip centre is this
                                         # far above its top, whichever is higher (0 = 3 cm; a long one keeps
                                         # 3 cm: the bag failed more often lifted that far)

    def validate(self) -> None:
        if self.release_back_m < 0 or self.short_release_clear_m < 0:
            raise ValueError("release_back_m and short_release_clear_m must be >= 0")
        if not 0 < self.lead_scale <= 1:
            raise ValueError("lead_scale must be in (0, 1]")
        if self.time_scale < 1:
            raise ValueError("time_scale must be >= 1")
        if not 0 < self.grasp_scale <= 2:
            raise ValueError("grasp_scale must be in (0, 2]")


@dataclass
class LeaderConfig:
    """``[leader]``: the leader command as a person's hand in a data glove moves it (the paper's leader):
    each joint at most this fast and accelerating at most this much, braking to stop on its target."""

    max_vel_rad_s: float = 4.0           # per joint (0 = unbounded); a human finger joint reaches ~5-10 rad/s at
                                         # most in a fast grasp, a glove operator dragging an object moves slower
    max_acc_rad_s2: float = 40.0         # per joint (0 = unbounded); full speed from rest in 0.1 s (2 ticks)
    noise_rad: float = 0.0               # std per joint of a smooth perturbation added to the command sent
                                         # (0 = off); the trial keeps the unperturbed command as the label
    noise_time_s: float = 0.5            # correlation time of that perturbation (Ornstein-Uhlenbeck)

    def validate(self) -> None:
        for name in ("max_vel_rad_s", "max_acc_rad_s2", "noise_rad"):
            if not getattr(self, name) >= 0:  # NaN fails too
                raise ValueError(f"{name} must be >= 0 (0 = unbounded / off)")
        if not self.noise_time_s > 0:
            raise ValueError(f"noise_time_s must be > 0, got {self.noise_time_s}")


def _at_least_one(cfg: Any, names: tuple[str, ...]) -> None:
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1")


# The flat layout of earlier trial files (``meta.extra["controller_config"]``) and demonstrator files: each
# old key and where it lives now. DemoConfig reads either layout.
FLAT_KEYS: dict[str, str] = {
    "touch_start_tick": "touch.start_tick", "touch_lower_ticks": "touch.lower_ticks",
    "touch_hold_ticks": "touch.hold_ticks", "touch_lift_ticks": "touch.lift_ticks",
    "touch_finger_rad": "touch.finger_rad", "touch_lead_rad": "touch.lead_rad",
    "reach_ticks": "pull.reach_ticks", "lower_ticks": "pull.lower_ticks", "drag_ticks": "pull.pull_ticks",
    "release_ticks": "pull.release_ticks", "hook_clearance_m": "pull.hook_clearance_m",
    "hook_height_m": "pull.hook_height_m", "pull_height_frac": "pull.height_frac", "high_hook_m": "pull.high_hook_m",
    "high_hook_frac": "pull.high_hook_frac", "approach_height_m": "pull.approach_height_m",
    "drag_end_x_m": "pull.end_x_m", "object_stop_x_m": "pull.object_stop_x_m",
    "max_reach_error_m": "pull.max_reach_error_m", "lead_rad": "pull.lead_rad",
    "align_tol_deg": "align.tol_deg", "middle_band_deg": "align.middle_band_deg", "max_align_pulls": "align.max_pulls",
    "align_pull_length_m": "align.pull_length_m", "thumb_push_m": "align.thumb_push_m",
    "thumb_push_lever": "align.thumb_push_lever", "thumb_push_lever_thumb_side": "align.thumb_push_lever_thumb_side",
    "couple_push_m": "align.couple_push_m", "fence_pulls": "align.fence_pulls",
    "fence_push_max_x_m": "align.fence_push_max_x_m", "fence_pull_m": "align.fence_pull_m",
    "fine_pull_deg": "align.fine_pull_deg", "stopped_pull_x": "align.stopped_pull_x",
    "near_end_stop_first": "thumb.near_end_first", "near_end_stop_deg": "thumb.near_end_deg",
    "thumb_in_deg": "thumb.backstop_deg", "thumb_above_ticks": "thumb.above_ticks",
    "thumb_lower_ticks": "thumb.lower_ticks", "thumb_heights_m": "thumb.heights_m", "thumb_gap_m": "thumb.gap_m",
    "thumb_contact_m": "thumb.contact_m", "thumb_min_x_m": "thumb.min_x_m", "thumb_max_x_m": "thumb.max_x_m",
    "thumb_above_m": "thumb.above_m", "thumb_via_m": "thumb.via_m", "thumb_entry_low": "thumb.entry_low",
    "thumb_low_entry_height_m": "thumb.low_entry_height_m", "thumb_entry_lift_m": "thumb.entry_lift_m",
    "thumb_entry_back_m": "thumb.entry_back_m", "thumb_recentre_m": "thumb.recentre_m",
    "thumb_clear_m": "thumb.clear_m", "thumb_y_range_m": "thumb.y_range_m",
    "drag_pulls": "drag.pulls", "drag_skip_m": "drag.skip_m", "settle_max_ticks": "drag.settle_max_ticks",
    "settle_wait_ticks": "drag.settle_wait_ticks", "settle_move_m": "drag.settle_move_m",
    "settle_lift_m": "drag.settle_lift_m", "grasp_min_x_m": "drag.push_out_min_x_m",
    "push_out_ticks": "drag.push_out_ticks",
    "grasp_deadline_tick": "grasp.deadline_tick", "squeeze_ticks": "grasp.squeeze_ticks",
    "finger_squeeze_m": "grasp.finger_squeeze_m", "finger_lift_m": "grasp.finger_lift_m",
    "short_finger_lift_m": "grasp.short_finger_lift_m", "off_centre_squeeze_m": "grasp.off_centre_squeeze_m",
    "off_centre_m": "grasp.off_centre_m", "squeeze_balance": "grasp.balance", "squeeze_boost_max": "grasp.boost_max",
    "thumb_squeeze_m": "grasp.thumb_squeeze_m",
    "soft_lead_scale": "soft.lead_scale", "soft_time_scale": "soft.time_scale", "soft_grasp_scale": "soft.grasp_scale",
    "soft_release_back_m": "soft.release_back_m", "soft_short_release_clear_m": "soft.short_release_clear_m",
    "leader_max_vel_rad_s": "leader.max_vel_rad_s", "leader_max_acc_rad_s2": "leader.max_acc_rad_s2",
}
# Flat keys of options since removed, with the only value they ever had (a file may carry it; any other
# value is an error).
REMOVED_FLAT_KEYS: dict[str, Any] = {"palm_pose_is_inertial": False}


@dataclass
class DemoConfig:
    """The scripted demonstrator's settings, one table per phase or part (see the module doc).

    TOML-loadable with ``twin.config.load_config(DemoConfig, path)``: ``[touch]``, ``[pull]``, ``[align]``,
    ``[thumb]``, ``[drag]``, ``[grasp]``, ``[soft]``, ``[leader]`` tables, each field optional. The flat keys
    of earlier files (``FLAT_KEYS``, e.g. ``max_align_pulls = 2`` for ``[align] max_pulls = 2``) are read too.
    """

    touch: TouchConfig = field(default_factory=TouchConfig)
    pull: PullConfig = field(default_factory=PullConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    thumb: ThumbConfig = field(default_factory=ThumbConfig)
    drag: DragConfig = field(default_factory=DragConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    soft: SoftConfig = field(default_factory=SoftConfig)
    leader: LeaderConfig = field(default_factory=LeaderConfig)

    def validate(self) -> None:
        for f in fields(self):
            getattr(self, f.name).validate()

    @classmethod
    def migrate(cls, data: dict[str, Any]) -> dict[str, Any]:
        """``data`` (a dict of this config's tables) with the flat keys of ``FLAT_KEYS`` moved into their
        tables. ValueError names an unknown top-level key (with the close names, flat or dotted), a key
        given both ways, and a removed option set to a value it never had."""
        tables = {f.name for f in fields(cls)}
        out = {k: (dict(v) if k in tables and isinstance(v, dict) else v) for k, v in data.items()
               if k in tables}
        for key, value in data.items():
            if key in tables:
                continue
            if key in REMOVED_FLAT_KEYS:
                if value != REMOVED_FLAT_KEYS[key]:
                    raise ValueError(f"{key} = {value!r}: this option was removed (only "
                                     f"{REMOVED_FLAT_KEYS[key]!r} is accepted, and ignored)")
                continue
            if key not in FLAT_KEYS:
                close = difflib.get_close_matches(key, list(FLAT_KEYS) + list(FLAT_KEYS.values()), n=2, cutoff=0.7)
                hint = "; did you mean " + " or ".join(
                    f"{m!r}" + (f" ({FLAT_KEYS[m]})" if m in FLAT_KEYS else "") for m in close) + "?" if close else ""
                raise ValueError(f"unknown field {key!r}{hint} (tables: {', '.join(sorted(tables))})")
            table, name = FLAT_KEYS[key].split(".")
            sub = out.setdefault(table, {})
            if not isinstance(sub, dict):
                continue  # the table itself is malformed: the loader reports it
            if name in sub:
                raise ValueError(f"{key} and {FLAT_KEYS[key]} both given")
            sub[name] = value
        return out


@dataclass
class _Segment:
    """Joint-space motion: q0 -> q1 (16,) rad over ticks [t0, t1), smoothstep; lead caps the leader lead."""

    t0: int
    t1: int
    q0: np.ndarray
    q1: np.ndarray
    lead_rad: float  # max leader-follower lead per joint (soft.lead_scale already applied)
    tag: str
    squeeze: np.ndarray | None = None  # (16,) extra leader offset added on top (grasp)

    def at(self, t: int) -> np.ndarray:
        s = 1.0 if self.t1 <= self.t0 else min(1.0, max(0.0, (t - self.t0) / (self.t1 - self.t0)))
        s = s * s * (3 - 2 * s)
        return self.q0 + s * (self.q1 - self.q0)


def _braking_speed(dist: np.ndarray, amax: float) -> np.ndarray:
    """The largest per-tick step (rad) from which steps shrinking by ``amax`` each tick stop within ``dist``:
    n steps of n*amax, (n-1)*amax, ... cover amax*n(n+1)/2."""
    if not np.isfinite(amax):
        return np.full_like(dist, np.inf)
    n = np.floor((np.sqrt(1.0 + 8.0 * dist / amax) - 1.0) / 2.0)
    return np.maximum(n * amax, np.minimum(dist, amax))


class LeaderMotion:
    """The leader command as a person's hand follows a plan (``LeaderConfig``): each joint moves toward the
    planned command at most ``max_vel_rad_s`` fast and changes its speed by at most ``max_acc_rad_s2``,
    braking so it can stop on the target (time-optimal within the bounds), and stops hard at a joint
    limit. Starts at rest where the hand is; one call per 20 Hz tick (``TICK_S``)."""

    def __init__(self, config: LeaderConfig, spec: HandSpec) -> None:
        self.config = config
        self.spec = spec
        self.reset()

    def reset(self) -> None:
        self._leader: np.ndarray | None = None  # (16,) rad: the last command sent
        self._vel = np.zeros(16)  # (16,) rad per tick: its last step

    def moved_to(self, sent_rad: np.ndarray) -> None:
        """The command that actually went out this tick was ``sent_rad`` (16,) rad (another controller
        drove): the motion continues from there, its last step being the one to it (within the speed bound)."""
        sent = np.asarray(sent_rad, dtype=np.float64).reshape(16)
        if self._leader is not None:
            if np.array_equal(sent, self._leader):
                return  # its own command went out
            vmax = self.config.max_vel_rad_s * TICK_S if self.config.max_vel_rad_s > 0 else np.inf
            self._vel = np.clip(sent - (self._leader - self._vel), -vmax, vmax)  # the step began at _leader - _vel
        self._leader = sent.copy()

    def step(self, plan_rad: np.ndarray, q_rad: np.ndarray) -> np.ndarray:
        """The (16,) rad command of this tick toward ``plan_rad`` (16,) rad; ``q_rad`` (16,) rad, the hand's
        joints, is where the first command starts from rest. A 0 bound is no bound: the plan as it is."""
        c = self.config
        if self._leader is None:
            self._leader = np.asarray(q_rad, dtype=np.float64).copy()
        vmax = c.max_vel_rad_s * TICK_S if c.max_vel_rad_s > 0 else np.inf
        amax = c.max_acc_rad_s2 * TICK_S * TICK_S if c.max_acc_rad_s2 > 0 else np.inf
        e = plan_rad - self._leader
        # the fastest step from which the joint can still brake to rest on the target (per tick)
        v_des = np.sign(e) * np.minimum(np.minimum(np.abs(e), vmax), _braking_speed(np.abs(e), amax))
        v_prev = self._vel
        v = np.clip(np.clip(v_des, v_prev - amax, v_prev + amax), -vmax, vmax)
        lo, hi = self.spec.lower_rad - self._leader, self.spec.upper_rad - self._leader
        v = np.clip(v, np.maximum(lo, v_prev - amax), np.minimum(hi, v_prev + amax))  # a limit stops it hard
        self._vel = v
        self._leader = np.where(v == e, plan_rad, self._leader + v)  # within the bounds: the plan exactly
        return self._leader.copy()


def object_yaw_deg(object_quat: np.ndarray) -> float:
    """Yaw (deg, [0, 180)) of the object's long axis (object x) about +z from world +x, undirected."""
    a = quat_to_matrix(object_quat)[:, 0]
    return float(math.degrees(math.atan2(a[1], a[0])) % 180.0)


class ScriptedDemonstrator:
    """The scripted human (see module doc). ``act(obs)`` needs ``obs.privileged`` (sim).

    What it shows of itself: ``config``; ``phase`` (the current ``Phase``) and ``phase_ticks`` (the tick
    each phase began: the planning tick of its first step); ``align_pulls`` and ``drag_pulls_done`` (the
    pulls so far); ``log`` (its decisions as ``(tick, phase, note)`` text, kept in the trial file);
    ``leader`` (the ``LeaderMotion`` its commands pass through); the scene of the last observation
    (``table_z``, ``near_face_x``, ``far_face_x``) and the fingertips' forward kinematics (``tip_world``).
    """

    name = "demo"

    def __init__(self, spec: HandSpec, config: DemoConfig | None = None) -> None:
        self.spec = spec
        self.config = config or DemoConfig()
        self.config.validate()
        self.kin = kinematics(spec)
        self.leader = LeaderMotion(self.config.leader, spec)  # the plan as a person's hand follows it
        self.reset()

    # ------------------------------------------------------------------ protocol
    def reset(self, info: dict[str, Any] | None = None) -> None:
        self.info = dict(info or {})
        self.tick = 0
        self.phase = Phase.TOUCH
        self.phase_ticks: dict[Phase, int] = {Phase.TOUCH: 0}  # the tick each phase began (planning tick)
        self._deadline_checked = False
        self.segments: list[_Segment] = []
        self.align_pulls = 0
        self.drag_pulls_done = 0
        self.log: list[tuple[int, str, str]] = []  # (tick, phase, note): what the human decided
        self._q_rest: np.ndarray | None = None
        self._final_pull_planned = False
        self._push_due = False
        self._stop: np.ndarray | None = None  # where the thumb tip waits as the backstop (world m)
        self._recentred = False
        self._pushed_out = False
        self._fenced = False  # a fence pull (soft, thumb behind the near end) has turned the object
        self._touch_planned = False
        self._fp: np.ndarray | None = None
        # object position (3,) m at the last settle_wait_ticks + 1 observations
        self._positions: deque[np.ndarray] = deque(maxlen=self.config.drag.settle_wait_ticks + 1)
        self._rest_z: float | None = None  # object height (m) at the first observation, at rest on the table
        self._waited = 0  # ticks waited so far for the object to settle before the next drag-phase step
        self.leader.reset()
        self.label_rad: np.ndarray | None = None  # (16,) rad: the unperturbed command of the last tick
        self._noise = np.zeros(16)
        seed = int(self.info.get("seed", 0) or 0)
        self._noise_rng = np.random.default_rng([NOISE_STREAM, seed if seed >= 0 else 0])

    def sent(self, cmd_rad: np.ndarray) -> None:
        """Another controller drove this tick and sent ``cmd_rad`` (16,) rad, not the command ``act``
        returned: the next command continues from it (``LeaderMotion.moved_to``), as a person's hand would
        from where it is."""
        self.leader.moved_to(cmd_rad)

    def _perturb(self, cmd: np.ndarray) -> np.ndarray:
        """``cmd`` (16,) rad with this tick's perturbation added (``leader.noise_rad``), inside the limits."""
        c = self.config.leader
        a = math.exp(-TICK_S / c.noise_time_s)
        self._noise = a * self._noise + math.sqrt(1.0 - a * a) * c.noise_rad * self._noise_rng.standard_normal(16)
        return self.spec.clip_joints(cmd + self._noise)

    def act(self, obs: Observation) -> np.ndarray:
        if obs.privileged is None:
            raise ValueError("ScriptedDemonstrator needs privileged sim state (obs.privileged)")
        t = self.tick
        q = np.asarray(obs.joint_pos_rad, dtype=np.float64)
        if self._q_rest is None:
            self._q_rest = self._straight(q)
        self._read_scene(obs)
        if not self.segments or t >= self.segments[-1].t1:
            self._plan(t, q, obs)
        seg = self._current(t)
        target = seg.at(t)
        cmd = q + np.clip(target - q, -seg.lead_rad, seg.lead_rad)
        if seg.squeeze is not None:
            ramp = 1.0 if seg.t1 - seg.t0 > 1000 else min(1.0, (t - seg.t0 + 1) / max(1, seg.t1 - seg.t0))
            cmd = target + ramp * seg.squeeze * (self.config.soft.grasp_scale if self.soft else 1.0)
        cmd = self.leader.step(self.spec.clip_joints(cmd), q)
        self.tick += 1
        if self.config.leader.noise_rad > 0:
            self.label_rad = cmd
            return self._perturb(cmd)
        return cmd

    # ------------------------------------------------------------------ scene
    def _read_scene(self, obs: Observation) -> None:
        pr = obs.privileged
        if pr.palm_pose is None:
            raise ValueError("ScriptedDemonstrator needs the palm pose (obs.privileged.palm_pose)")
        pose = np.asarray(pr.palm_pose, dtype=np.float64)
        self.R_palm = quat_to_matrix(pose[3:])
        self.p_palm = pose[:3].copy()
        self.long = pr.object_long
        self.soft = pr.object_soft
        self.size = np.asarray((0.05, 0.05, 0.05) if pr.object_size_m is None else pr.object_size_m, dtype=np.float64)
        self.obj_pose = np.asarray(pr.object_pose, dtype=np.float64)
        self.yaw = object_yaw_deg(self.obj_pose[3:])
        self.table_z = float(np.asarray(pr.table_pos_m)[2])
        self.nodes = None if pr.object_nodes_m is None else np.asarray(pr.object_nodes_m, dtype=np.float64)
        self._fp = None  # the footprint of this observation, built when planning needs it
        self._positions.append(self.obj_pose[:3].copy())
        if self._rest_z is None:
            self._rest_z = float(self.obj_pose[2])

    def _footprint(self) -> np.ndarray:
        """(N, 3) points of the object's surface (world m): a box/sphere sampled at the object's pose,
        plus the FEM nodes of a soft object (a coarse mesh alone leaves gaps along a face line).
        Built once per observation."""
        if self._fp is not None:
            return self._fp
        R = quat_to_matrix(self.obj_pose[3:])
        h = self.size / 2
        g = np.linspace(-1, 1, 9)
        if abs(self.size[0] - self.size[1]) < 1e-6 and abs(self.size[1] - self.size[2]) < 1e-6:
            th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
            ring = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], 1) * h[0]
            pts = ring
        else:
            xx, yy, zz = np.meshgrid(g, g, np.array([-1.0, 0.0, 1.0]), indexing="ij")
            pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], 1) * h
        pts = self.obj_pose[:3] + pts @ R.T
        self._fp = pts if self.nodes is None else np.concatenate([pts, self.nodes], 0)
        return self._fp

    def _pull_height(self, h_m: float | None = None, frac: float | None = None) -> float:
        """Height (m above the table) for a tip pulling or pinching the object: ``h_m`` (default
        ``pull.hook_height_m``), but at most ``frac`` (default ``pull.height_frac``) of the object's height, so
        low objects are held below their top, not over it."""
        c = self.config
        h = c.pull.hook_height_m if h_m is None else h_m
        return min(h, (c.pull.height_frac if frac is None else frac) * max(self._top_z() - self.table_z, 1e-3))

    def _top_z(self) -> float:
        pts = self._footprint()
        return float(pts[:, 2].max())

    def _face_x(self, y: float, band_m: float, far: bool) -> float | None:
        pts = self._footprint()
        sel = np.abs(pts[:, 1] - y) <= band_m
        if not sel.any():
            return None
        xs = pts[sel, 0]
        return float(xs.max() if far else xs.min())

    def near_face_x(self, y: float, band_m: float = 0.008) -> float | None:
        """World x of the object's near (-x) boundary along the line y = ``y`` (None: the line misses it)."""
        return self._face_x(y, band_m, far=False)

    def far_face_x(self, y: float, band_m: float = 0.008) -> float | None:
        """World x of the object's far (+x) boundary along the line y = ``y`` (None: the line misses it)."""
        return self._face_x(y, band_m, far=True)

    # ------------------------------------------------------------------ kinematics
    def to_palm(self, p_world: np.ndarray) -> np.ndarray:
        return self.R_palm.T @ (np.asarray(p_world, dtype=np.float64) - self.p_palm)

    def tip_world(self, q: np.ndarray, finger: str) -> np.ndarray:
        return self.p_palm + self.R_palm @ self.kin.point(q, TIP_LINKS[finger])

    def ik(self, finger: str, p_world: np.ndarray, q0: np.ndarray) -> tuple[np.ndarray, float]:
        """Joint config with ``finger``'s tip at ``p_world`` (others = q0) and the residual (m).

        The thumb's IK has local minima from its swung-out start pose: when the given seed does not
        reach, two swung-in seeds are tried and the best solution is kept."""
        seeds = [np.asarray(q0, dtype=np.float64)]
        if finger == "thumb":
            for th in THUMB_IK_SEEDS:
                qs = seeds[0].copy()
                qs[12:16] = th
                seeds.append(self.spec.clip_joints(qs))
        best: tuple[np.ndarray, float] | None = None
        for q_seed in seeds:
            qq = self.kin.finger_ik(finger, self.to_palm(p_world), q_seed, self.spec, iters=40)
            err = float(np.linalg.norm(self.tip_world(qq, finger) - np.asarray(p_world)))
            if best is None or err < best[1] - 1e-4:
                best = (qq, err)
            if best[1] <= self.config.pull.max_reach_error_m:
                break
        return best

    def _straight(self, q: np.ndarray) -> np.ndarray:
        """Fingers straight and slightly raised (above every object), thumb where it is."""
        r = np.array(q, dtype=np.float64)
        for f in HOOK_FINGERS:
            i = FINGER_JOINTS[f]
            r[list(i)] = [0.0, -0.15, 0.0, 0.0]
        return self.spec.clip_joints(r)

    # ------------------------------------------------------------------ planning
    def _current(self, t: int) -> _Segment:
        for s in self.segments:
            if s.t0 <= t < s.t1:
                return s
        return self.segments[-1]

    def _add(self, t0: int, dur: int, q0: np.ndarray, q1: np.ndarray, tag: str, lead: float | None = None,
             squeeze: np.ndarray | None = None, full_lead: bool = False) -> int:
        """Append a segment ``q0 -> q1`` over ``dur`` ticks from ``t0``; returns its end tick. ``lead`` (default
        ``pull.lead_rad``) is scaled by ``soft.lead_scale`` on a soft object unless ``full_lead`` (a stiff fence)."""
        c = self.config
        dur = max(1, int(dur))
        lead = (c.pull.lead_rad if lead is None else lead) * (c.soft.lead_scale if self.soft and not full_lead else 1.0)
        self.segments.append(_Segment(t0, t0 + dur, np.array(q0, float), np.array(q1, float), lead, tag, squeeze))
        return t0 + dur

    def _ticks(self, n: int) -> int:
        return int(round(n * (self.config.soft.time_scale if self.soft else 1.0)))

    def _enter(self, phase: Phase, t: int) -> None:
        """Go over to ``phase`` at tick ``t`` (``phase_ticks`` keeps the tick each phase began)."""
        self.phase_ticks.setdefault(phase, t)
        self.phase = phase

    def _note(self, t: int, note: str) -> None:
        self.log.append((t, self.phase.value, note))

    def _plan(self, t: int, q: np.ndarray, obs: Observation) -> None:
        """Plan the next segments at tick ``t``: the current phase's step plans them, or it hands over to
        the next phase, whose step then runs in the same tick."""
        last = self.segments[-1].q1 if self.segments else q
        self._deadline_checked = False
        while not self._PHASE_STEPS[self.phase](self, t, last):
            pass

    def _check_deadline(self, t: int) -> None:
        """Past ``grasp.deadline_tick`` the next pull is the final one (checked once per planning tick)."""
        if self._deadline_checked:
            return
        self._deadline_checked = True
        c = self.config
        if t >= c.grasp.deadline_tick and self.phase in (Phase.ALIGN, Phase.DRAG) and not self._final_pull_planned:
            self._note(t, "grasp deadline: final hooking pull")
            self.drag_pulls_done = max(self.drag_pulls_done, c.drag.pulls - 1)
            self._enter(Phase.DRAG, t)

    def _step_touch(self, t: int, last: np.ndarray) -> bool:
        """Touch: lower the straight fingers onto the object and lift them (the human feels where it is)."""
        c = self.config
        if not self.segments and c.thumb.near_end_first and self.long and self._near_end_on_thumb_side():
            # the near end lies on the thumb's side: the thumb takes its place behind it before the
            # touch, while the object still lies where it was put (the touch draws it toward the palm)
            self._plan_thumb_stop(t, last, near_end=True)
            return True
        if not self._touch_planned:
            self._touch_planned = True
            rest = self._rest_with_thumb(last)
            t = self._add(t, c.touch.start_tick, last, rest, "settle", lead=1.0)
            qt = rest.copy()
            for f in HOOK_FINGERS:  # lower the (almost straight) fingers about their base joints
                qt[list(FINGER_JOINTS[f][1:])] = c.touch.finger_rad
            t = self._add(t, c.touch.lower_ticks, rest, qt, "touch", lead=c.touch.lead_rad)
            t = self._add(t, c.touch.hold_ticks, qt, qt, "touch-hold", lead=c.touch.lead_rad)
            self._add(t, c.touch.lift_ticks, qt, rest, "lift", lead=1.0)
            return True
        self._enter(Phase.ALIGN if self.long else Phase.DRAG, t)
        self._note(t, f"touched; yaw {self.yaw:.1f}°, long={self.long}, soft={self.soft}")
        return False

    def _step_align(self, t: int, last: np.ndarray) -> bool:
        """Align (long objects): far-end pulls turn the object toward the palm axis, the thumb as a pivot."""
        c = self.config
        if self._stop is None:
            err = self.yaw - 90.0
            if abs(err) <= c.thumb.backstop_deg or self.align_pulls >= c.align.max_pulls:
                self._plan_thumb_stop(t, last)
                return True
            if self.align_pulls == 0 and self._near_end_on_thumb_side():
                # the near end lies on the thumb's (+y) side: the thumb waits behind it from the start, so
                # the far-end pulls turn the object about that end and cannot sweep it under the palm
                self._plan_thumb_stop(t, last, near_end=True)
                return True
        self._check_deadline(t)
        if self.phase != Phase.ALIGN:
            return False
        if abs(self.yaw - 90.0) <= c.align.tol_deg or self.align_pulls >= c.align.max_pulls:
            self._note(t, f"aligned at yaw {self.yaw:.1f}° after {self.align_pulls} pulls")
            self._enter(Phase.DRAG, t)
            return False
        if self._push_due:
            self._push_due = False
            if self._plan_thumb_push(t, last):
                return True
        if self._plan_align_pull(t, last):
            self.align_pulls += 1
            self._push_due = c.align.thumb_push_m > 0
            return True
        self._note(t, "no finger reaches behind the far face; dragging")
        self._enter(Phase.DRAG, t)
        return False

    def _step_drag(self, t: int, last: np.ndarray) -> bool:
        """Drag: the thumb waits behind the near face; hooked pulls draw the object against it."""
        c = self.config
        self._check_deadline(t)
        if self.soft and self._wait_to_settle(t, last):
            return True
        if self._stop is None:  # the thumb comes in as the backstop before the first drag pull
            self._plan_thumb_stop(t, last)
            return True
        if not self._recentred and abs(float(self._stop[1]) - float(self.obj_pose[1])) > c.thumb.recentre_m \
                and t < c.grasp.deadline_tick:
            # it waited behind the near end while the object turned: move it to the centre line for the
            # pinch, if it reaches behind the near face there (else it would land on the object). Not past
            # the deadline: the move would put off the final pull, and the pinch, to the end of the trial
            self._recentred = True
            spot = self._thumb_spot(last)
            p, near, res = spot
            if res <= c.pull.max_reach_error_m and p[0] <= near - c.thumb.gap_m + 0.003:
                self._plan_thumb_stop(t, last, low=True, spot=spot)
                return True
            self._note(t, "the thumb does not reach behind the near face on the centre line; it stays")
        # the final (hooking) pull starts by the grasp deadline: if the next one could not, this one is final
        next_start = t + self._ticks(c.pull.reach_ticks + c.pull.lower_ticks + c.pull.pull_ticks + c.pull.release_ticks)
        final = self.drag_pulls_done >= c.drag.pulls - 1 or self._at_stop() or next_start > c.grasp.deadline_tick
        if final and not self._pushed_out and self._plan_push_out(t, last):
            return True
        if self.drag_pulls_done < c.drag.pulls and self._plan_pull(t, last, HOOK_FINGERS, final=final):
            self.drag_pulls_done += 1
            self._final_pull_planned = final
            if final:
                self._enter(Phase.GRASP, t)
            return True
        self._enter(Phase.GRASP, t)
        return False

    def _step_grasp(self, t: int, last: np.ndarray) -> bool:
        """Grasp: pinch the object between the hooked fingers (far face) and the thumb (near face)."""
        self._plan_grasp(t, last)
        self._enter(Phase.HOLD, t)
        return True

    def _step_hold(self, t: int, last: np.ndarray) -> bool:
        """Hold: keep the last segment (the squeeze) to the end of the trial."""
        s = self.segments[-1]
        self.segments.append(_Segment(t, t + 10_000, s.q1, s.q1, s.lead_rad, "hold", s.squeeze))
        return True

    _PHASE_STEPS = {Phase.TOUCH: _step_touch, Phase.ALIGN: _step_align, Phase.DRAG: _step_drag,
                    Phase.GRASP: _step_grasp, Phase.HOLD: _step_hold}

    def _plan_push_out(self, t: int, q: np.ndarray) -> bool:
        """Before the final pull: if the object's centre lies nearer the wrist than
        ``drag.push_out_min_x_m`` (world x), the thumb (the backstop) pushes it out by the difference, as far
        as the thumb reaches, and stays there as the new backstop. True: a push was planned."""
        c = self.config
        self._pushed_out = True
        if c.drag.push_out_min_x_m is None:  # (the drag phase has placed the backstop: self._stop is set)
            return False
        d = min(c.drag.push_out_min_x_m - float(self.obj_pose[0]), c.thumb.max_x_m - float(self._stop[0]))
        if d < 0.005:
            return False
        stop = self._stop + np.array([d, 0.0, 0.0])
        if self.ik("thumb", stop, q)[1] > c.pull.max_reach_error_m:
            return False
        self._note(t, f"object near the wrist (x {self.obj_pose[0]:.3f} m): the thumb pushes it {1e3 * d:.0f} mm out")
        self._stop = stop
        self._tip_path(t, q, "thumb", [stop.copy()], self._ticks(c.drag.push_out_ticks), "thumb-push")
        return True

    def _wait_to_settle(self, t: int, q: np.ndarray) -> bool:
        """Hold still for ``drag.settle_wait_ticks`` if the object is still moving or lifted off the table (a
        released soft object springs back; a pull planned on where it was lands on it). At most
        ``drag.settle_max_ticks`` in a row, and never past the grasp deadline. True: a wait was planned."""
        c = self.config
        if t < c.grasp.deadline_tick and self._waited < c.drag.settle_max_ticks and not self._settled():
            self._waited += c.drag.settle_wait_ticks
            self._add(t, c.drag.settle_wait_ticks, q, q, "wait")
            return True
        self._waited = 0
        return False

    def _settled(self) -> bool:
        """The object moved at most ``drag.settle_move_m`` over the last ``drag.settle_wait_ticks`` ticks and lies
        at most ``drag.settle_lift_m`` above its starting height."""
        c = self.config
        if len(self._positions) < self._positions.maxlen:
            return True
        moved = float(np.linalg.norm(self._positions[-1] - self._positions[0]))
        return moved <= c.drag.settle_move_m and float(self.obj_pose[2]) - self._rest_z <= c.drag.settle_lift_m

    def _near_end_on_thumb_side(self) -> bool:
        """yaw - 90° >= ``thumb.near_end_deg`` (> 0): the near end lies on the thumb's (+y) side, where the
        thumb waits behind it while the far-end pulls turn the object."""
        c = self.config
        return c.thumb.near_end_deg > 0 and self.yaw - 90.0 >= c.thumb.near_end_deg

    def _hook_heights(self) -> list[float]:
        """Alignment-pull hook heights (m above the table) to try in order: the normal one, then ``pull.high_hook_m``."""
        c = self.config
        hs = [self._pull_height()]
        if c.pull.high_hook_m is not None:
            h = self._pull_height(c.pull.high_hook_m, c.pull.high_hook_frac)
            if h > hs[0] + 1e-3:
                hs.append(h)
        return hs

    def _hook(self, finger: str, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(q above the hook, q at the hook, hook point) for ``finger`` or None if not reachable."""
        c = self.config
        tip = self.tip_world(q0, finger)
        ys = [tip[1]]
        # lateral shift toward the object's centre line if the finger's own line misses or is out of reach
        ys += [tip[1] + s * (self.obj_pose[1] - tip[1]) for s in (0.35, 0.7)]
        for y in ys:
            xf = self.far_face_x(y)
            if xf is None:
                continue
            hook = np.array([xf + c.pull.hook_clearance_m, y, self.table_z + self._pull_height()])
            q_hook, err = self.ik(finger, hook, q0)
            if err > c.pull.max_reach_error_m:
                continue
            above = hook + np.array([0.0, 0.0, max(c.pull.approach_height_m, self._top_z() - hook[2] + 0.012)])
            q_above, _ = self.ik(finger, above, q0)
            return q_above, q_hook, hook
        return None

    def _rest_with_thumb(self, q_from: np.ndarray) -> np.ndarray:
        q_rest = self._q_rest.copy()
        q_rest[12:16] = q_from[12:16]  # the thumb stays where it is (out of the way, or the backstop)
        return q_rest

    def _plan_pull(self, t: int, q_from: np.ndarray, fingers: tuple[str, ...], final: bool = False) -> bool:
        """A drag pull: ``fingers`` hook behind the far face and pull along -x until the near face reaches
        the stop (the waiting thumb)."""
        c = self.config
        q_rest = self._rest_with_thumb(q_from)
        hooks = {}
        near = float(self._footprint()[:, 0].min())
        for f in fingers:
            h = self._hook(f, q_rest)
            if h is not None:
                qa, qh, hook = h
                end = hook.copy()
                end[0] = max(c.pull.end_x_m, hook[0] - max(0.0, near - self._stop_face_x()))
                hooks[f] = (qa, qh, hook, end)
        if not hooks:
            return False
        self._note(t, f"pull with {'+'.join(hooks)} at yaw {self.yaw:.1f}°")
        self._schedule_pull(t, q_from, q_rest, hooks, final)
        return True

    def _plan_align_pull(self, t: int, q_from: np.ndarray) -> bool:
        """An alignment pull: one finger hooks the far long face as near its far end as it can reach
        and pulls perpendicular to the object's axis (toward the palm side): a torque that turns the
        axis toward 90°. The finger with the longest lever wins; ties go to the paper's choice
        (index for yaw < 90°, ring ("little") for yaw > 90°, else middle)."""
        c = self.config
        q_rest = self._rest_with_thumb(q_from)
        e, n = self._axes()
        err = self.yaw - 90.0
        pref = "middle" if abs(err) < c.align.middle_band_deg else ("index" if err < 0 else "ring")
        best = next((b for h in self._hook_heights()
                     if (b := self._align_hook(h, q_rest, pref, e, n)) is not None), None)
        if best is None:
            return False
        frac, f, hook, q_hook = best
        above = hook + np.array([0.0, 0.0, max(c.pull.approach_height_m, self._top_z() - hook[2] + 0.012)])
        q_above, _ = self.ik(f, above, q_rest)
        d = -n
        if self._stop is not None:  # turning about the near end on the thumb: pull straight in (no lateral drift)
            d = (1.0 - c.align.stopped_pull_x) * d + c.align.stopped_pull_x * np.array([-1.0, 0.0, 0.0])
        near_end_side = self._stop is not None and (self._stop[1] - self.obj_pose[1]) * err > 0
        fence = self.soft and near_end_side and self.align_pulls < c.align.fence_pulls
        length = c.align.pull_length_m
        if self._fenced and c.align.fine_pull_deg > 0:
            length *= min(1.0, abs(err) / c.align.fine_pull_deg)
        end = hook + d / max(np.linalg.norm(d), 1e-9) * (c.align.fence_pull_m if fence else length)
        hooks = {f: (q_above, q_hook, hook, end)}
        note = ""
        if fence or self.soft and near_end_side and c.align.couple_push_m > 0:
            # soft: the waiting thumb pushes the near end out while the finger pulls the far end in (a couple that
            # turns the object about its centre; turned about its near end, the soft bag is swept under the palm)
            # or holds it (a fence: the object turns about the fence point); only on the near end's side, where the
            # thumb's +x push turns the object the right way
            push = self._stop.copy()
            push[0] = max(push[0], c.align.fence_push_max_x_m) if fence else min(push[0] + c.align.couple_push_m, c.thumb.max_x_m)
            _, res = self.ik("thumb", push, q_from)
            if res <= c.pull.max_reach_error_m and push[0] > self._stop[0] + 1e-3:
                hooks["thumb"] = (q_from, q_from, self._stop.copy(), push)
                note = f", {'holds; ' if fence else ''}the thumb pushes the near end " \
                       f"{1e3 * (push[0] - self._stop[0]):.0f} mm out"
                self._fenced = self._fenced or fence
        self._note(t, f"align pull with {f} at yaw {self.yaw:.1f}° (lever {frac:.2f} of the half length){note}")
        self._schedule_pull(t, q_from, q_rest, hooks, False, thumb_stays="thumb" in hooks, full_lead=fence)
        if "thumb" in hooks:
            self._stop = hooks["thumb"][3].copy()  # the thumb waits where its push ended
        return True

    def _align_hook(self, h: float, q_rest: np.ndarray, pref: str, e: np.ndarray,
                    n: np.ndarray) -> tuple[float, str, np.ndarray, np.ndarray] | None:
        """The alignment hook at height ``h`` (m above the table) with the longest lever: (lever fraction of the
        half length, finger, hook point (3,) world m, q at the hook) or None where no finger reaches; ties go
        to ``pref``; ``e``, ``n``: ``_axes()``."""
        c = self.config
        best = None
        for f in (pref,) + tuple(x for x in HOOK_FINGERS if x != pref):
            for frac in np.linspace(0.95, 0.25, 8):
                contact = self.obj_pose[:3] + n * self.size[1] / 2 + e * frac * self.size[0] / 2
                hook = contact + n * c.pull.hook_clearance_m
                hook[2] = self.table_z + h
                q_hook, res = self.ik(f, hook, q_rest)
                if res <= c.pull.max_reach_error_m:
                    if best is None or frac > best[0] + 1e-9:
                        best = (frac, f, hook, q_hook)
                    break
        return best

    def _axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(e, n): the object's long axis toward its far (+x) end and the outward normal of its far long
        face, both horizontal unit vectors (3,) in the world."""
        e = quat_to_matrix(self.obj_pose[3:])[:, 0].copy()
        e[2] = 0.0
        e /= max(np.linalg.norm(e), 1e-9)
        if e[0] < 0:
            e = -e
        n = np.array([e[1], -e[0], 0.0])
        return e, (-n if n[0] < 0 else n)

    def _plan_thumb_push(self, t: int, q_from: np.ndarray) -> bool:
        """After an alignment pull: the thumb pushes the near long face, between the centre and the near
        end, outward along n. A far-end pull turns the object about its near end and so sweeps it
        toward the palm; this push moves it back out and turns it the same way (a couple over the
        two steps). Only where the thumb reaches."""
        c = self.config
        q_rest = self._rest_with_thumb(q_from)
        e, n = self._axes()
        # the right thumb comes in from +y: where the near end lies on that side (yaw > 90°) its links
        # knock the end face, so it pushes at the centre (drift compensation only)
        lo, hi = c.align.thumb_push_lever if e[1] > 0 else c.align.thumb_push_lever_thumb_side
        for frac in np.linspace(hi, lo, 5):
            contact = self.obj_pose[:3] - n * self.size[1] / 2 - e * frac * self.size[0] / 2
            hook = contact - n * (c.thumb.gap_m + 0.008)
            hook[2] = self.table_z + self._pull_height(c.thumb.heights_m[0])
            q_hook, res = self.ik("thumb", hook, q_rest)
            if res > c.pull.max_reach_error_m:
                continue
            above = hook + np.array([0.0, 0.0, max(c.thumb.above_m, self._top_z() - hook[2] + 0.015)])
            q_above, _ = self.ik("thumb", above, q_hook)
            self._note(t, f"thumb pushes the near face out at yaw {self.yaw:.1f}°")
            self._schedule_pull(t, q_from, q_rest, {"thumb": (q_above, q_hook, hook, hook + n * c.align.thumb_push_m)}, False)
            return True
        return False

    def _schedule_pull(self, t: int, q_from: np.ndarray, q_rest: np.ndarray, hooks: dict, final: bool,
                       thumb_stays: bool = False, full_lead: bool = False) -> None:
        """reach above the hooks -> lower onto them -> pull each tip straight to its end point (IK
        waypoints) -> lift and straighten (unless ``final``: the grasp starts from the hooked pose).
        ``full_lead``: the pull keeps the rigid-object lead on a soft object (a stiff fence)."""
        c = self.config
        q_above, q_hook = q_rest.copy(), q_rest.copy()
        for f, (qa, qh, _, _) in hooks.items():
            idx = list(FINGER_JOINTS[f])
            q_above[idx], q_hook[idx] = qa[idx], qh[idx]
        n_way = 4
        ways = []
        qw = q_hook.copy()
        for k in range(1, n_way + 1):
            for f, (_, _, hook, end) in hooks.items():
                qf, _ = self.ik(f, hook + (end - hook) * k / n_way, qw)
                idx = list(FINGER_JOINTS[f])
                qw[idx] = qf[idx]
            ways.append(qw.copy())
        # the release: on a soft object each tip first backs off the face it pressed (q_back), then it lifts
        # 3 cm, or on a short soft object until it is soft.short_release_clear_m above the top (q_up)
        back_m = c.soft.release_back_m if self.soft else 0.0
        clear_z = self._top_z() + c.soft.short_release_clear_m \
            if self.soft and not self.long and c.soft.short_release_clear_m > 0 else None
        q_back, q_up = qw.copy(), qw.copy()
        for f, (_, _, hook, end) in hooks.items():
            if f == "thumb" and thumb_stays:
                continue
            idx = list(FINGER_JOINTS[f])
            p_tip = self.tip_world(qw, f)
            if back_m > 0:
                d = hook - end
                q_back[idx] = self.ik(f, p_tip + d / max(float(np.linalg.norm(d)), 1e-9) * back_m, q_back)[0][idx]
                p_tip = self.tip_world(q_back, f)
            lift = 0.03 if clear_z is None else max(0.03, clear_z - float(p_tip[2]))
            q_up[idx] = self.ik(f, p_tip + np.array([0.0, 0.0, lift]), q_back)[0][idx]
        if thumb_stays:  # the waiting thumb pushed along: it stays where it ended (the caller moves the backstop)
            q_rest = q_rest.copy()
            q_rest[12:16] = qw[12:16]
        # reach along straight tip lines (IK waypoints): a joint-space sweep from the straight finger
        # arcs down through the object's far side and knocks it
        n_reach = 4
        reach = []
        qr = np.array(q_from, dtype=np.float64)  # IK chain of the moving fingers
        starts = {f: self.tip_world(q_from, f) for f in hooks}
        goals = {f: self.tip_world(q_above, f) for f in hooks}
        for k in range(1, n_reach + 1):
            qk = q_from + (q_rest - q_from) * k / n_reach  # the other fingers relax to the rest pose
            for f in hooks:
                qf, _ = self.ik(f, starts[f] + (goals[f] - starts[f]) * k / n_reach, qr)
                idx = list(FINGER_JOINTS[f])
                qr[idx] = qf[idx]
                qk[idx] = qf[idx]
            reach.append(qk)
        reach[-1] = q_above
        prev = np.array(q_from, dtype=np.float64)
        for w in reach:
            t = self._add(t, self._ticks(c.pull.reach_ticks / n_reach), prev, w, "reach", lead=1.0)
            prev = w
        t = self._add(t, self._ticks(c.pull.lower_ticks), q_above, q_hook, "lower", lead=0.2)
        prev = q_hook
        for w in ways:
            t = self._add(t, self._ticks(c.pull.pull_ticks / n_way), prev, w, "pull", full_lead=full_lead)
            prev = w
        if final:
            return
        if back_m > 0:
            t = self._add(t, self._ticks(c.pull.release_ticks // 2), prev, q_back, "back off", lead=1.0)
            prev = q_back
        t = self._add(t, self._ticks(c.pull.release_ticks // 2), prev, q_up, "release", lead=1.0)
        self._add(t, self._ticks(c.pull.release_ticks - c.pull.release_ticks // 2), q_up, q_rest, "straighten", lead=1.0)

    def _at_stop(self) -> bool:
        """The near face is already within ``drag.skip_m`` of where a drag would bring it (the thumb)."""
        if self._stop is None:
            return False
        near = self.near_face_x(float(self._stop[1]))
        return near is not None and near - self._stop_face_x() <= self.config.drag.skip_m

    def _stop_face_x(self) -> float:
        """World x where a drag pull should bring the object's near face (against the thumb when it waits)."""
        if self._stop is None:
            return self.config.pull.object_stop_x_m
        return float(self._stop[0] + self.config.thumb.gap_m - self.config.thumb.contact_m)

    def _thumb_spot(self, q: np.ndarray, near_end: bool = False) -> tuple[np.ndarray, float, float]:
        """Where the thumb tip waits behind the near face: (point (3,) world m, near-face x, IK residual m).

        Candidates: lines y near the object's centre (nearest first) inside ``thumb.y_range_m`` and the
        heights ``thumb.heights_m``; the first the thumb reaches (IK residual <= ``pull.max_reach_error_m``)
        ``thumb.gap_m`` behind the near face wins. Without one, the reachable point nearest to the
        centre line is used (clipped to ``thumb.min_x_m`` .. ``thumb.max_x_m``).
        """
        c = self.config
        y0 = float(self.obj_pose[1])
        if near_end:  # the line through the object's nearest (-x) point
            pts = self._footprint()
            y0 = float(pts[np.argmin(pts[:, 0]), 1])
        ys = sorted({float(np.clip(y0 + d, *c.thumb.y_range_m)) for d in np.arange(-0.06, 0.061, 0.02)},
                    key=lambda y: (abs(y - y0), -y))
        for y in ys:
            near = self.near_face_x(y)
            if near is None:
                continue
            for h in c.thumb.heights_m:
                h = self._pull_height(h)
                p = np.array([min(near - c.thumb.gap_m, c.thumb.backstop_max_x_m), y, self.table_z + h])
                _, res = self.ik("thumb", p, q)
                if res <= c.pull.max_reach_error_m:
                    return p, near, res
        y = float(np.clip(y0, *c.thumb.y_range_m))
        near = self.near_face_x(y)
        near = float(self._footprint()[:, 0].min()) if near is None else near
        x = float(np.clip(near - c.thumb.gap_m, c.thumb.min_x_m, c.thumb.backstop_max_x_m))
        p = np.array([x, y, self.table_z + self._pull_height(c.thumb.heights_m[0])])
        _, res = self.ik("thumb", p, q)
        return p, near, res

    def _plan_thumb_stop(self, t: int, q_from: np.ndarray, near_end: bool = False, low: bool = False,
                         spot: tuple[np.ndarray, float, float] | None = None) -> None:
        """Bring the thumb tip just behind the near face: a backstop the drag pulls the object against,
        and the pinch's opposing digit. ``low`` (or a tall object, or ``near_end``): in along a line
        behind the near face; else high through ``thumb.via_m``, then down onto the spot. ``spot``: a
        ``_thumb_spot(q_from, near_end)`` result already at hand."""
        c = self.config
        q = np.array(q_from, dtype=np.float64)
        stop, near, _ = spot if spot is not None else self._thumb_spot(q, near_end)
        self._stop = stop
        n = self._ticks(c.thumb.above_ticks)
        where = f"thumb backstop at ({stop[0]:.3f}, {stop[1]:.3f}, {stop[2]:.3f}) m, near face {near:.3f} m"
        if low or c.thumb.entry_low and (near_end or self._top_z() - self.table_z > c.thumb.low_entry_height_m):
            # the thumb hangs below the palm (over a tall object its links touch it): from where it is, along
            # y lines behind the near face, just above the stop's height, then forward onto the stop
            self._note(t, where + " (low entry)")
            p0 = self.tip_world(q, "thumb")
            z_e = stop[2] + c.thumb.entry_lift_m
            pts = []
            for y in np.linspace(p0[1], stop[1], 5):
                # as far back as the thumb reaches, no further in than the stop's own line; where the line
                # misses the object, no further in than where the thumb is
                face = self.near_face_x(float(y), band_m=0.02)
                x = min(p0[0], stop[0]) if face is None else min(face, stop[0] + c.thumb.entry_back_m) \
                    - c.thumb.entry_back_m
                while x < stop[0] - 0.005 and self.ik("thumb", np.array([x, y, z_e]), q)[1] > c.pull.max_reach_error_m:
                    x += 0.005
                pts.append(np.array([x, y, z_e]))
            pts.append(stop)
            self._tip_path(t, q, "thumb", pts, n + self._ticks(c.thumb.lower_ticks), "thumb-in")
            return
        # high: clear of the object's top by thumb_clear_m (its links hang lower than the tip)
        clear_z = self._top_z() + c.thumb.clear_m
        above = stop + np.array([0.0, 0.0, max(c.thumb.above_m, clear_z - stop[2])])
        via = np.asarray(c.thumb.via_m, dtype=np.float64).copy()
        via[2] = max(via[2], clear_z + 0.01)
        q_via, _ = self.ik("thumb", via, q)
        q_above, _ = self.ik("thumb", above, q_via)
        q_stop, err = self.ik("thumb", stop, q_above)
        self._note(t, where + f", IK residual {1e3 * err:.1f} mm")
        t = self._add(t, n // 2, q, q_via, "thumb-up", lead=1.0)
        # in along a straight tip line (IK waypoints): a joint-space sweep dips the thumb into the object
        p_via, prev, n_in = self.tip_world(q_via, "thumb"), q_via, 4
        for k in range(1, n_in + 1):
            qk = q_above if k == n_in else self.ik("thumb", p_via + (above - p_via) * k / n_in, prev)[0]
            t = self._add(t, (n - n // 2) // n_in if k < n_in else (n - n // 2) - ((n - n // 2) // n_in) * (n_in - 1),
                          prev, qk, "thumb-in", lead=1.0)
            prev = qk
        self._add(t, self._ticks(c.thumb.lower_ticks), q_above, q_stop, "thumb-down", lead=0.3)

    def _tip_path(self, t: int, q_from: np.ndarray, finger: str, points: list[np.ndarray], ticks: int, tag: str,
                  per_leg: int = 3) -> int:
        """Move ``finger``'s tip along the polyline ``points`` (world m) from where it is, as IK waypoints
        (``per_leg`` per leg) spread over ``ticks``; returns the end tick."""
        prev = np.array(q_from, dtype=np.float64)
        start = self.tip_world(prev, finger)
        legs = [(a, b) for a, b in zip([start] + points[:-1], points)]
        n_way = len(legs) * per_leg
        k = 0
        for a, b in legs:
            for i in range(1, per_leg + 1):
                qk, _ = self.ik(finger, a + (b - a) * i / per_leg, prev)
                k += 1
                dur = ticks * k // n_way - ticks * (k - 1) // n_way
                t = self._add(t, dur, prev, qk, tag, lead=1.0 if k < n_way else 0.3)
                prev = qk
        return t

    def _squeeze_weights(self, q: np.ndarray) -> dict[str, float]:
        """Per-finger squeeze scale in [0, 1] so that the hooked fingers' pull (-x, on the far face) acts on
        the thumb's line y: unbalanced, the pinch is a couple that turns a long object in the hand.
        Fingers whose tips are not down at the object (above its top) get 1 (they touch nothing)."""
        w = {f: 1.0 for f in HOOK_FINGERS}
        if self._stop is None or not self.long or not self.config.grasp.balance:
            return w
        y_t = float(self._stop[1])
        tips = {f: self.tip_world(q, f) for f in HOOK_FINGERS}
        top = self._top_z()
        ys = {f: float(p[1]) for f, p in tips.items() if p[2] < top}
        for _ in range(2 * len(ys)):
            tot = sum(w[f] for f in ys)
            if tot <= 0:
                break
            err = sum(w[f] * ys[f] for f in ys) / tot - y_t
            if abs(err) < 0.003:
                break
            side = [f for f in ys if (ys[f] - y_t) * err > 0 and w[f] > 0]
            if not side:
                break
            f = max(side, key=lambda g: abs(ys[g] - y_t))  # take weight off the finger furthest on that side
            # the weight that puts the centroid on y_t: sum_{g != f} w_g (y_g - y_t) + w_f (y_f - y_t) = 0
            rest = sum(w[g] * (ys[g] - y_t) for g in ys if g != f)
            w[f] = float(np.clip(-rest / (ys[f] - y_t), 0.0, 1.0))
        # the balanced fingers make up the lost grip force, up to squeeze_boost_max each
        tot = sum(w[f] for f in ys)
        if ys and tot > 0:
            k = min(len(ys) / tot, self.config.grasp.boost_max)
            for f in ys:
                w[f] *= k
        return w

    def _plan_grasp(self, t: int, q_from: np.ndarray) -> None:
        """Pinch: the fingers stay hooked behind the far face and the thumb waits behind the near face;
        both squeeze (leader targets past the faces: the PD law turns the overshoot into force)."""
        c = self.config
        q = np.array(q_from, dtype=np.float64)
        sq = np.zeros(16)
        w = self._squeeze_weights(q)
        off = abs(float(self.obj_pose[1]) - float(self._stop[1])) if self._stop is not None else 0.0
        squeeze_m = c.grasp.off_centre_squeeze_m if self.soft and self.long and off > c.grasp.off_centre_m else c.grasp.finger_squeeze_m
        lift_m = ((c.grasp.soft_finger_lift_m if self.soft else c.grasp.finger_lift_m) if self.long
                  else c.grasp.short_finger_lift_m)
        for f in HOOK_FINGERS:  # overshoot of each hooked tip toward the palm (and up, on a long object)
            tip = self.tip_world(q, f)
            qf, _ = self.ik(f, tip + w[f] * np.array([-squeeze_m, 0.0, lift_m]), q)
            idx = list(FINGER_JOINTS[f])
            sq[idx] = qf[idx] - q[idx]
        if self._stop is not None:
            thumb_lift = c.grasp.thumb_lift_m if self.long and not self.soft else 0.0
            q_in, _ = self.ik("thumb", self._stop + np.array([c.grasp.thumb_squeeze_m, 0.0, thumb_lift]), q)
            sq[12:16] = q_in[12:16] - q[12:16]
        self._note(t, f"pinch at yaw {self.yaw:.1f}°, object ({self.obj_pose[0]:.3f}, {self.obj_pose[1]:.3f}) m, "
                      f"{off:.3f} m off the thumb's line, finger overshoot {1e3 * squeeze_m:.0f} mm, squeeze "
                      + ", ".join(f"{f} {w[f]:.2f}" for f in HOOK_FINGERS) + ", "
                      f"near face {float(self._footprint()[:, 0].min()):.3f} m")
        t = self._add(t, self._ticks(c.grasp.squeeze_ticks), q, q, "squeeze", squeeze=sq)
        self._add(t, 10_000, q, q, "hold", squeeze=sq)
