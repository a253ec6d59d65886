"""One simulated trial as a task: build the sim hand, run a controller, evaluate, write the trial file.

`run_trial_task` is the runner `twin collect` and `twin eval` fan out over processes or Ray.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from twin.backends.sim import SimBackend, SimBackendConfig
from twin.config import config_from_dict, config_to_dict
from twin.control.demo import DemoConfig, ScriptedDemonstrator
from twin.control.evaluate import SuccessCriteria, evaluate_sim_grasp
from twin.control.loop import PAPER_TRIAL_TICKS, run_episode
from twin.control.replay import HoldController, ReplayController
from twin.core.trial import write_trial
from twin.orchestrate.plan import TrialTask
from twin.sim.config import SceneConfig
from twin.sim.objects import load_object_spec, object_source
from twin.sim.world import SimulationDiverged

CONTROLLERS = ("demo", "hold", "replay", "policy", "dagger")


def make_controller(name: str, spec, *, checkpoint: str | os.PathLike | None = None,
                    trial: str | os.PathLike | None = None, closed_loop_ratio: float = 0.5,
                    device: str = "cpu", demo: dict[str, Any] | None = None, expert_share: float = 0.0,
                    label_from_sent: bool = True):
    """A controller by name: ``demo`` (scripted demonstrator; ``demo`` overrides ``DemoConfig`` fields as
    ``{table: {field: value}}`` or the flat keys of ``twin.control.demo.FLAT_KEYS``),
    ``hold`` (home pose), ``replay`` (open-loop leader joints of ``trial``), ``policy`` (a trained
    ``checkpoint``), ``dagger`` (that policy drives, blended with the demonstrator by ``expert_share``; the
    demonstrator's command is the label: ``twin.control.dagger``)."""
    if demo and name not in ("demo", "dagger"):
        raise ValueError(f"demonstrator options given for controller {name!r}")
    if name == "demo":
        return ScriptedDemonstrator(spec, config_from_dict(DemoConfig, demo or {}, "demo options"))
    if name == "hold":
        return HoldController(spec.home_rad)
    if name == "replay":
        if trial is None:
            raise ValueError("controller 'replay' needs a trial file (--trial)")
        return ReplayController(trial)
    if name == "policy":
        if checkpoint is None:
            raise ValueError("controller 'policy' needs --checkpoint")
        from twin.learn.policy import load_policy  # torch: imported only when a policy runs

        return load_policy(checkpoint, closed_loop_ratio=closed_loop_ratio, device=device)
    if name == "dagger":
        if checkpoint is None:
            raise ValueError("controller 'dagger' needs a policy checkpoint to label (--checkpoint)")
        from twin.control.dagger import DAggerController

        expert = make_controller("demo", spec, demo=demo)
        learner = make_controller("policy", spec, checkpoint=checkpoint, closed_loop_ratio=closed_loop_ratio,
                                  device=device)
        return DAggerController(learner, expert, expert_share, learner_name=str(checkpoint),
                                label_from_sent=label_from_sent)
    raise ValueError(f"unknown controller {name!r}; expected one of {CONTROLLERS}")


def build_scene(object_name: str, orientation_deg: float | None, seed: int, options: dict[str, Any] | None = None):
    """The SceneConfig of a task (``options['scene']`` overrides fields, e.g. randomisation)."""
    base = config_to_dict(SceneConfig())
    base["object"] = object_name
    if orientation_deg is not None and np.isfinite(orientation_deg):
        base["yaw_deg"] = float(orientation_deg)
    base["seed"] = int(seed)
    for k, v in (options or {}).get("scene", {}).items():
        base[k] = v
    return config_from_dict(SceneConfig, base, f"scene of {object_name}")


# DemoConfig fields (table.field) a search attempt varies (geometry, force, tolerances), each by up to
# +-VARIANT_SPREAD, drawn in this order
VARIANT_FIELDS = ("pull.hook_clearance_m", "pull.hook_height_m", "align.pull_length_m", "align.thumb_push_m",
                  "pull.end_x_m", "pull.lead_rad", "grasp.finger_squeeze_m", "grasp.thumb_squeeze_m", "thumb.gap_m",
                  "align.tol_deg")
VARIANT_SPREAD = 0.2


def demo_variant(demo: dict[str, Any] | None, attempt: int, seed: int) -> dict[str, Any]:
    """The DemoConfig overrides (``{table: {field: value}}``) of search attempt ``attempt`` on the scene of
    ``seed``: attempt 0 is ``demo`` unchanged; a later one is ``demo`` (in the table layout) with each of
    ``VARIANT_FIELDS`` scaled by a factor in 1 +- VARIANT_SPREAD drawn from an RNG of (seed, attempt), so a
    search is reproducible from its seed."""
    if attempt == 0:
        return dict(demo or {})
    base = config_to_dict(config_from_dict(DemoConfig, dict(demo or {}), "demo options"))
    rng = np.random.default_rng([int(seed), int(attempt), 0x5EA4C])
    out = {table: dict(v) if isinstance(v, dict) else v for table, v in DemoConfig.migrate(dict(demo or {})).items()}
    for path in VARIANT_FIELDS:
        table, name = path.split(".")
        scale = float(rng.uniform(1 - VARIANT_SPREAD, 1 + VARIANT_SPREAD))
        out.setdefault(table, {})[name] = float(base[table][name]) * scale
    return out


def run_sim_trial(object_name: str, orientation_deg: float | None, seed: int, controller: str = "demo", *,
                  ticks: int = PAPER_TRIAL_TICKS, evaluate: bool = True, options: dict[str, Any] | None = None,
                  progress: bool = False, early_table_retract_tick: int | None = None):
    """Run one sim trial; returns the Trial with ``meta.success`` filled (when ``evaluate``).

    ``options``: ``backend`` and ``scene`` (field overrides), ``demo`` (DemoConfig field overrides),
    ``checkpoint``, ``trial``, ``closed_loop_ratio``, ``expert_share`` and ``label_from_sent`` (dagger),
    ``attempts`` (demo only: a search that reruns the same scene with ``demo_variant`` 1, 2, ... until one
    succeeds, at most this many runs in all; the trial returned is the first success, or the last run that
    did not diverge (a run whose soft object diverges is a failed attempt; if every run diverges, the last
    ``SimulationDiverged`` is raised), and ``meta.extra["demo_attempts"]`` lists each run's overrides and
    result)."""
    options = dict(options or {})
    attempts = int(options.pop("attempts", 1))
    if attempts < 1:
        raise ValueError(f"attempts must be >= 1, got {attempts}")
    if attempts > 1 and (controller != "demo" or not evaluate):
        raise ValueError("a search (attempts > 1) needs the demo controller and the success evaluation")
    if attempts == 1:
        return _run_sim_trial(object_name, orientation_deg, seed, controller, ticks=ticks, evaluate=evaluate,
                              options=options, progress=progress, early_table_retract_tick=early_table_retract_tick)
    record, trial, diverged = [], None, None
    for k in range(attempts):
        opts = dict(options, demo=demo_variant(options.get("demo"), k, seed))
        try:
            trial = _run_sim_trial(object_name, orientation_deg, seed, controller, ticks=ticks, evaluate=True,
                                   options=opts, progress=progress, early_table_retract_tick=early_table_retract_tick)
        except SimulationDiverged as exc:  # a run whose soft object exploded is a failed attempt
            diverged = exc
            record.append({"attempt": k, "success": False, "demo": opts["demo"], "diverged": str(exc)})
            continue
        ok = bool(trial.meta.success.get("success", False))
        record.append({"attempt": k, "success": ok, "demo": opts["demo"]})
        if ok:
            break
    if trial is None:
        raise diverged
    trial.meta.extra["demo_attempts"] = record
    return trial


def _run_sim_trial(object_name: str, orientation_deg: float | None, seed: int, controller: str, *, ticks: int,
                   evaluate: bool, options: dict[str, Any], progress: bool, early_table_retract_tick: int | None):
    cfg = config_from_dict(SimBackendConfig, options.get("backend", {}), "backend options")
    scene = build_scene(object_name, orientation_deg, seed, options)
    with SimBackend(cfg) as backend:
        ctrl = make_controller(controller, backend.spec, checkpoint=options.get("checkpoint"),
                               trial=options.get("trial"),
                               closed_loop_ratio=float(options.get("closed_loop_ratio", 0.5)),
                               demo=options.get("demo"), expert_share=float(options.get("expert_share", 0.0)),
                               label_from_sent=bool(options.get("label_from_sent", True)))
        on_tick = None
        if early_table_retract_tick is not None:
            def on_tick(k, obs, cmd):  # the "table leaves before the grasp" failure case
                if k == early_table_retract_tick:
                    backend.retract_table()
        result = run_episode(backend, ctrl, ticks, seed=seed, scene=scene, progress=progress, on_tick=on_tick)
        trial = result.trial
        if controller == "replay":
            trial.meta.extra["replayed_trial"] = str(options["trial"])  # what open-loop replay sent
        if evaluate:
            trial.meta.success = evaluate_sim_trial(backend, trial, object_name)
    return trial


def evaluate_sim_trial(backend: Any, trial: Any, object_name: str) -> dict[str, Any]:
    """The paper's success check on a sim episode just run on ``backend`` (still open): the trial's last
    leader command stays applied while the table moves away (``evaluate_sim_grasp``)."""
    backend.command(trial.leader_rad[-1])
    return evaluate_sim_grasp(backend, SuccessCriteria(), long_object=load_object_spec(object_name).long)


def demo_settings_differ(task: TrialTask, extra: dict[str, Any]) -> str | None:
    """A demonstrator trial file found where ``task`` writes (a resumed ``twin collect``): the settings it
    records (``extra["controller_config"]``) against those ``task`` runs with now, as
    ``"demonstrator settings TABLE.FIELD RECORDED != NOW, ..."``; None where they agree, the file records
    none, or ``task`` searches (``attempts`` > 1: each kept run records its own variant). A field the file
    does not record differs: it was made by a version without it."""
    if task.controller != "demo" or int(task.options.get("attempts", 1)) > 1:
        return None
    got = extra.get("controller_config")
    if not isinstance(got, dict):
        return None
    try:
        got = DemoConfig.migrate(got)
    except ValueError as exc:
        return f"demonstrator settings unreadable ({exc})"
    want = config_to_dict(config_from_dict(DemoConfig, dict(task.options.get("demo") or {}), "demo options"))
    diffs = []
    for table, values in want.items():
        rec = got.get(table)
        rec = rec if isinstance(rec, dict) else {}
        diffs += [f"{table}.{name} {rec.get(name, 'not recorded')!r} != {value!r}"
                  for name, value in values.items() if rec.get(name, "not recorded") != value]
    if not diffs:
        return None
    return "demonstrator settings " + ", ".join(diffs[:3]) + (f" and {len(diffs) - 3} more" if len(diffs) > 3 else "")


def run_trial_task(task: TrialTask, out_path: str | os.PathLike) -> dict[str, Any]:
    """The `twin collect` runner: writes the trial of ``task`` atomically to ``out_path`` and returns a summary."""
    opts = dict(task.options)
    text = task.object_toml  # an object file of the user's travels as text: run it from a copy
    with object_source(task.object, text) as obj:
        trial = run_sim_trial(str(obj), task.orientation_deg, int(task.seed), task.controller,
                              ticks=int(opts.pop("ticks", PAPER_TRIAL_TICKS)), evaluate=bool(opts.pop("evaluate", True)),
                              options=opts)
    if text:
        trial.meta.extra["object_toml"] = text  # the trial file keeps the object it ran (render reads it)
    write_trial(trial, Path(out_path))
    return {"path": str(out_path), "ticks": trial.n_ticks, **trial.meta.success}
