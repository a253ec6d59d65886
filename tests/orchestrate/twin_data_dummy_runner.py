"""A stand-in for twin.orchestrate.tasks:run_trial_task used by the collection tests (no physics).

``run(task, out_path)`` writes one small synthetic trial with ``write_trial`` and returns a summary.
Behaviour knobs (so CLI subprocess tests can steer it):
- env ``TWIN_DUMMY_SLEEP_S``: seconds to sleep before writing (a slow runner for kill tests)
- ``task.options["fail"]``: raise RuntimeError; ``task.options["crash"]``: kill the worker process
- ``task.options["n_ticks"]``: trial length (default 12)
- ``task.seed == int(env TWIN_DUMMY_FAIL_SEED)``: raise (failure without changing file names)
"""
from __future__ import annotations

import os
import time
from pathlib import Path

from twin.data import write_trial
from twin.data.synthetic import synthetic_trial


def run(task, out_path: Path) -> dict:
    sleep = float(os.environ.get("TWIN_DUMMY_SLEEP_S", "0") or 0)
    if sleep:
        time.sleep(sleep)
    if task.options.get("fail") or str(task.seed) == os.environ.get("TWIN_DUMMY_FAIL_SEED", ""):
        raise RuntimeError(f"dummy failure for seed {task.seed}")
    if task.options.get("crash"):
        os._exit(3)
    n = int(task.options.get("n_ticks", 12))
    trial = synthetic_trial(n, seed=task.seed, object=task.object, orientation_deg=task.orientation_deg,
                            controller=task.controller, success=task.seed % 3 != 0)
    write_trial(trial, out_path)
    return {"n_ticks": n, "success": trial.meta.success["success"], "pid": os.getpid()}


def write_garbage(task, out_path: Path) -> dict:
    """A broken runner: writes a file that is not a trial."""
    Path(out_path).write_bytes(b"not a trial")
    return {}


def write_wrong_task(task, out_path: Path) -> dict:
    """A broken runner: writes a valid trial of another seed."""
    write_trial(synthetic_trial(8, seed=task.seed + 1, object=task.object, orientation_deg=task.orientation_deg),
                out_path)
    return {}
