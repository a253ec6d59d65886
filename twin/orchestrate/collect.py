"""`twin collect`: run many trials in parallel (local processes or Ray), resumably, one file each.

    tasks = paper_plan()                                    # 240 TrialTasks, the paper's dataset shape
    report = collect(tasks, "runs/paper", workers=8)       # or ray_address="auto"
    print(report.format())

A *runner* does one trial: ``runner(task: TrialTask, out_path: Path) -> dict`` writes ONE trial file
to ``out_path`` with ``twin.data.write_trial`` and returns a small JSON-able summary. It is named as
``"module:function"`` (imported inside each worker) or passed as a picklable module-level callable.
The toolkit's runner is ``twin.orchestrate.tasks:run_trial_task``.

Guarantees
- A file under its final name in ``out_dir`` is complete and verified: the runner writes into
  ``out_dir/.staging/``; the engine checks the file (seal, headers, metadata = the task) and only then
  renames it into place. Killing a run (even SIGKILL) loses at most the trials in flight.
- Resumable: a task whose final file exists and verifies is skipped. A final file that fails to
  verify is moved to ``out_dir/.corrupt/`` (kept, never deleted) and redone. A final file that
  verifies but belongs to a different task (other controller, or a demonstrator trial recorded with
  other settings, such as an earlier version's defaults) is left alone and reported as failed, so one
  directory never mixes demonstrator settings.
- One failing trial never stops the run: errors (with the runner's traceback) go into the report.
  A worker process that dies (segfault) is replaced; its trials are retried once.
- One ``collect`` at a time per ``out_dir`` (an advisory lock file, released by the OS on kill).
- The plan and run config are saved next to the output: ``collect.toml`` and ``manifest.json``;
  the final report in ``collect_report.json``.

Local processes use the ``spawn`` start method (PyBullet and threads are not fork-safe).
Ray (optional extra ``twin[ray]``): ``ray_address="local"`` starts a private local instance,
``"auto"`` / ``"HOST:PORT"`` / ``"ray://HOST:PORT"`` connect to a cluster. Ray workers run the runner
into a local temporary file and send the bytes back, so the cluster needs no shared filesystem; the
driver writes and verifies each file.
"""
from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import importlib
import json
import math
import multiprocessing as mp
import os
import re
import shutil
import sys
import tempfile
import time
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from tqdm import tqdm

from twin import __version__
from twin.config import atomic_write_text, dumps_toml
from twin.core.trial import TrialError, TrialInfo, is_temporary, read_info
from twin.orchestrate.plan import TrialTask, check_plan
from twin.orchestrate.tasks import demo_settings_differ, run_trial_task

DEFAULT_RUNNER = f"{run_trial_task.__module__}:{run_trial_task.__name__}"  # named: workers import it

STAGING = ".staging"
CORRUPT = ".corrupt"
LOCK = ".collect.lock"


class CollectError(RuntimeError):
    """A collect run cannot start (bad plan, runner not importable, directory locked, no Ray)."""


# ---------------------------------------------------------------------------------------- report
@dataclass
class CollectReport:
    """Outcome of one ``collect`` call (file names relative to ``out_dir``)."""

    out_dir: str
    planned: int = 0
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # existed and verified
    failed: dict[str, str] = field(default_factory=dict)  # name -> error message
    quarantined: list[str] = field(default_factory=list)  # corrupt finals moved to .corrupt/
    summaries: dict[str, dict] = field(default_factory=dict)  # name -> runner summary
    trial_wall_s: dict[str, float] = field(default_factory=dict)  # name -> seconds in the runner
    wall_s: float = 0.0
    workers: int = 1
    backend: str = "processes"
    interrupted: bool = False

    @property
    def ok(self) -> bool:
        return not self.failed and not self.interrupted and len(self.done) + len(self.skipped) == self.planned

    @property
    def trials_per_hour(self) -> float:
        return len(self.done) / self.wall_s * 3600.0 if self.wall_s > 0 else float("nan")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ok"] = self.ok
        d["trials_per_hour"] = None if math.isnan(self.trials_per_hour) else round(self.trials_per_hour, 1)
        return d

    def format(self) -> str:
        lines = [f"collect {self.out_dir}: {len(self.done)} done, {len(self.skipped)} skipped (already there), "
                 f"{len(self.failed)} failed of {self.planned} planned in {self.wall_s:.1f} s "
                 f"({self.backend}, {self.workers} worker(s))" + (" -- INTERRUPTED" if self.interrupted else "")]
        for q in self.quarantined:
            lines.append(f"  corrupt file moved to {CORRUPT}/ and redone: {q}")
        for name, msg in self.failed.items():
            first = msg.strip().splitlines()[-1] if msg.strip() else msg
            lines.append(f"  FAILED {name}: {first}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------- worker side
def resolve_runner(runner: str | Callable) -> Callable:
    """``"module:function"`` -> the function (CollectError naming what is missing)."""
    if callable(runner):
        return runner
    mod, sep, fn = str(runner).partition(":")
    if not sep or not mod or not fn:
        raise CollectError(f"runner must be 'module:function', got {runner!r}")
    try:
        m = importlib.import_module(mod)
    except ImportError as exc:
        raise CollectError(f"runner {runner!r}: cannot import module {mod!r} ({exc})") from exc
    f = getattr(m, fn, None)
    if not callable(f):
        raise CollectError(f"runner {runner!r}: module {mod!r} has no function {fn!r}")
    return f


def _meta_matches(info: TrialInfo, task: TrialTask) -> str | None:
    m = info.meta
    bad = []
    want = task.recorded_object()
    if m.object != want:
        bad.append(f"object {m.object!r} != {want!r}")
    if math.isfinite(m.orientation_deg) and abs(m.orientation_deg - task.orientation_deg) > 1e-6:  # NaN: not recorded
        bad.append(f"orientation_deg {m.orientation_deg} != {task.orientation_deg}")
    if m.seed != task.seed:
        bad.append(f"seed {m.seed} != {task.seed}")
    if m.controller and m.controller != task.controller:
        bad.append(f"controller {m.controller!r} != {task.controller!r}")
    elif (settings := demo_settings_differ(task, m.extra)) is not None:
        bad.append(settings)
    return "; ".join(bad) if bad else None


def _verify(path: Path, task: TrialTask) -> TrialInfo:
    info = read_info(path, verify=True)
    why = _meta_matches(info, task)
    if why:
        raise TrialError(f"{path}: metadata does not match the task ({why})")
    return info


def _run_into(runner_ref: str | Callable, task: TrialTask, out_path: Path) -> tuple[dict, TrialInfo, float]:
    runner = resolve_runner(runner_ref)
    out_path.unlink(missing_ok=True)
    t0 = time.perf_counter()
    summary = runner(task, out_path)
    wall = time.perf_counter() - t0
    if not out_path.is_file():
        raise CollectError(f"runner returned without writing {out_path}")
    info = _verify(out_path, task)
    if summary is None:
        summary = {}
    if not isinstance(summary, dict):
        summary = {"summary": repr(summary)}
    return json.loads(json.dumps(summary, default=str)), info, wall


def _worker(runner_ref: str | Callable, task_d: dict, staging: str, final: str) -> dict:
    """Runs in a pool process: runner -> staging file -> verify -> rename to final. Never raises."""
    task = TrialTask.from_dict(task_d)
    stage = Path(staging)
    try:
        summary, info, wall = _run_into(runner_ref, task, stage)
        os.replace(stage, final)
        return {"ok": True, "summary": summary, "wall_s": wall, "n_ticks": info.n_ticks}
    except BaseException as exc:  # report everything, including SystemExit from a runner
        stage.unlink(missing_ok=True)
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"}


def _ray_worker(runner_ref: str | Callable, task_d: dict) -> dict:
    """Runs as a Ray task: runner -> local temporary file -> verify -> bytes back to the driver."""
    task = TrialTask.from_dict(task_d)
    with tempfile.TemporaryDirectory(prefix="twin-collect-") as d:
        stage = Path(d) / task.filename()
        try:
            summary, info, wall = _run_into(runner_ref, task, stage)
            return {"ok": True, "summary": summary, "wall_s": wall, "n_ticks": info.n_ticks,
                    "data": stage.read_bytes(), "host": os.uname().nodename if hasattr(os, "uname") else ""}
        except BaseException as exc:
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"}


# ---------------------------------------------------------------------------------- driver side
class _DirLock:
    """Advisory exclusive lock on ``out_dir/.collect.lock`` (POSIX flock; released on process death)."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / LOCK
        self.fh = None

    def __enter__(self) -> "_DirLock":
        try:
            import fcntl
        except ImportError:  # Windows: no lock
            return self
        self.fh = open(self.path, "a+")
        try:
            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.fh.seek(0)
            who = self.fh.read().strip()
            self.fh.close()
            self.fh = None
            raise CollectError(f"{self.path.parent}: another `twin collect` is writing here ({who or 'unknown pid'})")
        self.fh.seek(0)
        self.fh.truncate()
        self.fh.write(f"pid {os.getpid()} since {_dt.datetime.now().isoformat(timespec='seconds')}\n")
        self.fh.flush()
        return self

    def __exit__(self, *exc) -> None:
        if self.fh is not None:
            self.fh.close()  # closing releases the flock; the file itself stays (harmless)
            self.fh = None


def _clean_staging(out: Path) -> None:
    st = out / STAGING
    if st.is_dir():
        shutil.rmtree(st, ignore_errors=True)
    st.mkdir(parents=True, exist_ok=True)
    for p in out.iterdir():  # write_trial temporaries left by a runner killed while writing
        if p.is_file() and is_temporary(p):
            p.unlink(missing_ok=True)


def _quarantine(out: Path, name: str) -> str:
    qdir = out / CORRUPT
    qdir.mkdir(exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y%m%dT%H%M%S")
    dest = qdir / f"{name}.{stamp}.{os.getpid()}"
    os.replace(out / name, dest)
    return str(dest.relative_to(out))


def _runner_name(runner: str | Callable) -> str:
    if isinstance(runner, str):
        return runner
    return f"{getattr(runner, '__module__', '?')}:{getattr(runner, '__qualname__', repr(runner))}"


def _save_plan(out: Path, tasks: list[TrialTask], runner: str | Callable, workers: int, ray_address: str | None,
               config: dict[str, Any] | None) -> None:
    head = {
        "twin_version": __version__, "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(),
        "runner": _runner_name(runner), "workers": int(workers), "ray_address": ray_address or "",
        "n_tasks": len(tasks),
        "objects": sorted({t.object for t in tasks}),
        "orientations_deg": sorted({t.orientation_deg for t in tasks}),
        "controllers": sorted({t.controller for t in tasks}),
    }
    if config:
        head["config"] = json.loads(json.dumps(config, default=str))
    atomic_write_text(out / "collect.toml", dumps_toml(head))
    rows = ",\n".join("  " + json.dumps({"file": t.filename(), **t.to_dict()}, sort_keys=True, default=str)
                      for t in tasks)
    atomic_write_text(out / "manifest.json", "{\"runner\": " + json.dumps(head["runner"]) +
                      ",\n \"tasks\": [\n" + rows + "\n]}\n")


def _scan(out: Path, tasks: list[TrialTask], report: CollectReport) -> list[TrialTask]:
    todo = []
    for t in tasks:
        name = t.filename()
        final = out / name
        if not final.exists():
            todo.append(t)
            continue
        try:
            info = read_info(final, verify=True)
        except TrialError:
            report.quarantined.append(_quarantine(out, name))
            todo.append(t)
            continue
        why = _meta_matches(info, t)
        if why:
            report.failed[name] = (f"{final} exists but belongs to another task ({why}); left untouched -- "
                                   f"move it away or collect into another directory")
        else:
            report.skipped.append(name)
    return todo


def collect(tasks: Iterable[TrialTask], out_dir: str | os.PathLike, runner: str | Callable = DEFAULT_RUNNER,
            workers: int = 1, ray_address: str | None = None, progress: bool = True, *,
            max_tasks_per_child: int | None = None, config: dict[str, Any] | None = None) -> CollectReport:
    """Run ``tasks`` into ``out_dir`` (one trial file each, named ``task.filename()``); see module doc.

    ``workers``: local processes (>= 1; 0 runs in this process, for debugging); with ``ray_address``
    the number of trials in flight (0/1 = the cluster's CPU count). ``max_tasks_per_child`` recycles
    pool processes after that many trials (guards against leaks in long runs). ``config`` is extra
    information saved into ``collect.toml``. Returns the report (also saved as
    ``collect_report.json``); failures are in ``report.failed``, they do not raise.
    """
    tasks = list(tasks)
    check_plan(tasks)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(runner, str):
        resolve_runner(runner)  # fail before starting anything if it cannot be imported here
    backend = "ray" if ray_address else ("inline" if workers == 0 else "processes")
    report = CollectReport(out_dir=str(out), planned=len(tasks), workers=workers, backend=backend)
    t0 = time.perf_counter()
    with _DirLock(out):
        _clean_staging(out)
        _save_plan(out, tasks, runner, workers, ray_address, config)
        todo = _scan(out, tasks, report)
        bar = _bar(len(tasks), len(report.skipped) + len(report.failed), progress)
        try:
            if not todo:
                pass
            elif ray_address:
                _run_ray(todo, out, runner, workers, ray_address, report, bar)
            elif workers == 0:
                for t in todo:
                    _record(report, t, _worker(runner, t.to_dict(), str(out / STAGING / t.filename()),
                                               str(out / t.filename())), bar)
            else:
                _run_pool(todo, out, runner, workers, max_tasks_per_child, report, bar)
        except KeyboardInterrupt:
            report.interrupted = True
            raise
        finally:
            bar.close()
            report.wall_s = time.perf_counter() - t0
            atomic_write_text(out / "collect_report.json", json.dumps(report.to_dict(), indent=1, default=str) + "\n")
            shutil.rmtree(out / STAGING, ignore_errors=True)
    return report


def _bar(total: int, initial: int, progress: bool):
    return tqdm(total=total, initial=initial, desc="collect", unit="trial", file=sys.stderr,
                disable=not progress, dynamic_ncols=True)


def _record(report: CollectReport, task: TrialTask, res: dict, bar) -> None:
    name = task.filename()
    if res.get("ok"):
        report.done.append(name)
        report.summaries[name] = res.get("summary", {})
        report.trial_wall_s[name] = round(float(res.get("wall_s", float("nan"))), 4)
    else:
        report.failed[name] = res.get("error", "unknown error")
    bar.update(1)
    if report.failed:
        bar.set_postfix(failed=len(report.failed), refresh=False)


def _run_pool(todo: list[TrialTask], out: Path, runner, workers: int, max_tasks_per_child: int | None,
              report: CollectReport, bar) -> None:
    ctx = mp.get_context("spawn")

    def new_pool() -> cf.ProcessPoolExecutor:
        kw: dict[str, Any] = {"max_workers": workers, "mp_context": ctx}
        if max_tasks_per_child:
            kw["max_tasks_per_child"] = max_tasks_per_child
        return cf.ProcessPoolExecutor(**kw)

    queue = deque(todo)
    suspects: deque[TrialTask] = deque()  # in flight when a worker died: re-run one at a time
    pool = new_pool()
    inflight: dict[cf.Future, TrialTask] = {}

    def submit(t: TrialTask) -> None:
        fut = pool.submit(_worker, runner, t.to_dict(), str(out / STAGING / t.filename()), str(out / t.filename()))
        inflight[fut] = t

    try:
        while queue or suspects or inflight:
            if suspects:
                if not inflight:
                    submit(suspects.popleft())  # isolated: a crash now is unambiguous
            else:
                while queue and len(inflight) < workers:  # one per worker: a crash hits few innocents
                    submit(queue.popleft())
            alone = len(inflight) == 1
            finished, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
            broken: list[TrialTask] = []
            for fut in finished:
                t = inflight.pop(fut)
                try:
                    res = fut.result()
                except cf.process.BrokenProcessPool:
                    broken.append(t)
                    continue
                except Exception as exc:  # pickling problems etc.
                    res = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                _record(report, t, res, bar)
            if broken:
                # a worker died: every task in flight is suspect; a fresh pool re-runs them one by one
                broken += list(inflight.values())
                inflight.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                pool = new_pool()
                if alone and len(broken) == 1:
                    _record(report, broken[0], {"ok": False, "error": "the worker process died while running this "
                                                "trial (crash in the runner, or out of memory)"}, bar)
                else:
                    suspects.extend(broken)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _import_ray():
    try:
        import ray  # imported on use: ray (optional) is heavy to load
    except ImportError as exc:
        raise CollectError("--ray needs the optional Ray extra: pip install 'twin[ray]'") from exc
    return ray


def _run_ray(todo: list[TrialTask], out: Path, runner, workers: int, address: str, report: CollectReport,
             bar) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"address": address, "include_dashboard": False, "log_to_driver": False,
                              "configure_logging": False}
        if address == "local":
            if workers > 0:
                kw["num_cpus"] = workers
            # a private local instance: let its workers import what this process can (runner modules)
            paths = [p for p in sys.path if p and os.path.isdir(p)]
            kw["runtime_env"] = {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}
        ray.init(**kw)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=1)(_ray_worker)
        window = workers if workers > 1 else max(1, int(ray.cluster_resources().get("CPU", 1)))
        queue = deque(todo)
        inflight: dict[Any, TrialTask] = {}
        while queue or inflight:
            while queue and len(inflight) < window:
                t = queue.popleft()
                inflight[remote.remote(runner, t.to_dict())] = t
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                t = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:  # worker died twice, task cancelled, ...
                    res = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
                if res.get("ok"):
                    res = _land(out, t, res)
                _record(report, t, res, bar)
    finally:
        if started:
            ray.shutdown()


def _land(out: Path, task: TrialTask, res: dict) -> dict:
    """Write bytes from a Ray worker: staging file, fsync, verify, rename to the final name."""
    name = task.filename()
    stage = out / STAGING / name
    try:
        with open(stage, "wb") as fh:
            fh.write(res.pop("data"))
            fh.flush()
            os.fsync(fh.fileno())
        _verify(stage, task)
        os.replace(stage, out / name)
        return res
    except Exception as exc:
        stage.unlink(missing_ok=True)
        return {"ok": False, "error": f"{type(exc).__name__}: {exc} (while saving the Ray result)"}
