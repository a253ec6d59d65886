"""`twin bench` section "collect": trials per hour with 1 and 2 worker processes, measured in one run.

Uses the real runner (``twin.orchestrate.tasks:run_trial_task``) through the same ``collect()`` path as
`twin collect`, with short trials (``options={"ticks": ...}``, 40 ticks = 2 s quick, 100 otherwise).
When the real runner is not importable or fails, the section says so and also times the engine alone
with a synthetic runner (``twin.orchestrate.bench:synthetic_runner``, no physics) so the pool's overhead and
scaling are still visible; those numbers carry the ``engine_`` prefix.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

from twin.orchestrate.collect import DEFAULT_RUNNER, CollectError, collect, resolve_runner
from twin.orchestrate.plan import plan_tasks


def synthetic_runner(task, out_path: Path) -> dict:
    """A physics-free runner: one synthetic trial of ``options['n_ticks']`` ticks (default 630)."""
    from twin.data import write_trial
    from twin.data.synthetic import synthetic_trial

    n = int(task.options.get("n_ticks", 630))
    write_trial(synthetic_trial(n, seed=task.seed, object=task.object, orientation_deg=task.orientation_deg,
                                controller=task.controller), out_path)
    return {"n_ticks": n}


def _measure(runner: str, options: dict, n: int, prefix: str, res: dict) -> bool:
    ok = True
    for workers in (1, 2):
        tasks = plan_tasks("sponge", 90.0, range(100 * workers, 100 * workers + n), options=options)
        with tempfile.TemporaryDirectory(prefix="twin-bench-collect-") as d:
            t0 = time.perf_counter()
            rep = collect(tasks, d, runner=runner, workers=workers, progress=False)
            wall = time.perf_counter() - t0
        if rep.failed:
            res[f"{prefix}workers_{workers}_error"] = next(iter(rep.failed.values())).strip().splitlines()[-1]
            ok = False
            continue
        res[f"{prefix}trials_per_hour_{workers}w"] = round(n / wall * 3600.0, 1)
        walls = sorted(rep.trial_wall_s.values())
        res[f"{prefix}s_per_trial_in_runner_{workers}w"] = round(walls[len(walls) // 2], 3) if walls else None
    a, b = res.get(f"{prefix}trials_per_hour_1w"), res.get(f"{prefix}trials_per_hour_2w")
    if a and b:
        res[f"{prefix}speedup_2w_vs_1w"] = round(b / a, 2)
    return ok


def bench(quick: bool = False) -> dict:
    res: dict = {}
    n = 4 if quick else 8
    res["trials_per_run"] = n
    real_ok = False
    try:
        resolve_runner(DEFAULT_RUNNER)
        res["runner"] = DEFAULT_RUNNER
        res["ticks_per_trial"] = 40 if quick else 100
        real_ok = _measure(DEFAULT_RUNNER, {"ticks": res["ticks_per_trial"]}, n, "", res)
    except CollectError as exc:
        res["runner"] = "unavailable"
        res["real_runner_unavailable"] = str(exc)
    if not real_ok:
        _measure("twin.orchestrate.bench:synthetic_runner", {"n_ticks": 630}, n, "engine_", res)
    return res
