"""Evaluation campaigns: many trials run and scored as one result.

``evaluate_in_sim`` is the training run's closed-loop check (``twin train`` with ``eval_scenes``);
the paper's evaluation tables are planned in ``twin.orchestrate.plan`` and run by ``twin eval``.
"""
from __future__ import annotations

import os
import sys
from typing import Any

import torch  # the policy under evaluation is a torch model

from twin.learn.train import EvalScene
from twin.orchestrate.tasks import run_sim_trial
from twin.sim.world import SimulationDiverged


def evaluate_in_sim(checkpoint: str | os.PathLike, scenes: list[EvalScene], ticks: int,
                    closed_loop_ratio: float = 0.5) -> list[dict[str, Any]]:
    """Run the policy of ``checkpoint`` (model.json + normalizer.json beside it) closed-loop in the sim on
    each scene (``twin.orchestrate.tasks.run_sim_trial``, ``ticks`` control ticks, then the paper's success
    check); one row per scene: object, orientation_deg, seed, success, aligned, held, axis_error_deg.
    A scene whose soft object diverges (``SimulationDiverged``) is a failure, with an empty axis error and a
    warning on stderr. Restores this process's torch thread count (the policy sets its own)."""
    threads = torch.get_num_threads()
    rows = []
    try:
        for sc in scenes:
            try:
                tr = run_sim_trial(sc.object, sc.orientation_deg, sc.seed, "policy", ticks=ticks, evaluate=True,
                                   options={"checkpoint": str(checkpoint), "closed_loop_ratio": closed_loop_ratio})
            except SimulationDiverged as exc:
                print(f"[twin] sim evaluation: {exc}; counted as a failure", file=sys.stderr)
                rows.append({"object": sc.object, "orientation_deg": sc.orientation_deg, "seed": sc.seed,
                             "success": False, "aligned": False, "held": False, "axis_error_deg": ""})
                continue
            ok = tr.meta.success or {}
            rows.append({"object": sc.object, "orientation_deg": sc.orientation_deg, "seed": sc.seed,
                         "success": bool(ok.get("success", False)), "aligned": bool(ok.get("aligned", False)),
                         "held": bool(ok.get("held", False)), "axis_error_deg": ok.get("axis_error_deg", "")})
    finally:
        torch.set_num_threads(threads)
    return rows
