"""Stages side by side within a CPU budget (the local runner's scheduler).

The stage graph (DESIGN 3) lets ``head`` run beside ``detect → depth``. :func:`run_stages` starts
every stage whose dependencies are done while the budget has CPUs left, giving each a share of
it; a stage that runs alone runs in this process with the whole budget, stages that run at the
same time each run in a process of their own (:class:`StageProcess`), so each gets its own thread
limits, CPU time and decode counter. The processes fork from a ``forkserver`` that imported the
stage modules once (torch alone takes seconds to import; ``spawn`` where there is no
forkserver). The stages are CPU-bound Python, OpenCV, pycolmap and torch code: a process's
BLAS/OpenMP pools, OpenCV's pool and torch's intra-op threads are capped at its share
(:func:`limit_threads`). A stage's own worker threads are its parameters and stay as they are
(they are part of its key): the head's ``threads`` pools, and pycolmap's mapper and bundle
adjustment, which size their Ceres pools from the machine's cores (``-1``).

With a budget of 1 the stages run one after another in plan order in this process, as the
runner always did. The budget changes no folder, key or file of a stage whose numbers do not
depend on thread counts (the concurrency test checks the published labels byte for byte);
pycolmap's multi-threaded bundle adjustment is not bitwise repeatable from run to run on long
episodes, whatever the budget (docs/speed_2026-12-22.md).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import queue as queue_mod
import shutil
import sys
import threading
import traceback
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

from megovista_core.errors import InputError, MegovistaError
from megovista_core.params import Params
from megovista_core.progress import Progress, silent
from megovista_core.stage import (BUILTIN_STAGE_MODULES, StageInputs, StageRun, StageSpec, read_manifest,
                                  run_stage)

# Read by OpenMP (torch, OpenCV builds with OpenMP), OpenBLAS, MKL, numexpr and Accelerate when
# they load (a library a stage loads later); those already loaded are capped at run time.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS")
_POLL_S = 0.2
_CONTEXT: list[Any] = []  # the multiprocessing context, made once per process


def _context() -> Any:
    """The ``forkserver`` context (its server preloads the stage modules), else ``spawn``."""
    if not _CONTEXT:
        if "forkserver" in mp.get_all_start_methods():
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload([__name__, *BUILTIN_STAGE_MODULES])
        else:  # pragma: no cover - Windows
            ctx = mp.get_context("spawn")
        _CONTEXT.append(ctx)
    return _CONTEXT[0]


def cpu_budget(cpus: int | None = None) -> int:
    """The CPU budget of a run: ``cpus``, default this machine's cores (``os.cpu_count()``).

    Raises:
        InputError: ``cpus`` below 1.
    """
    if cpus is None:
        return max(1, os.cpu_count() or 1)
    if isinstance(cpus, bool) or not isinstance(cpus, int) or cpus < 1:
        raise InputError(f"the CPU budget must be a whole number >= 1, got {cpus!r}", field="cpus")
    return cpus


def limit_threads(n: int) -> None:
    """Cap this process's BLAS/OpenMP, OpenCV and torch threads at ``n``, for the rest of its
    life (the first thing a stage process does, before the stage's imports)."""
    from threadpoolctl import threadpool_limits

    for var in THREAD_ENV:
        os.environ[var] = str(n)
    threadpool_limits(n)  # the pools already loaded; those loaded later read the variables
    import cv2

    cv2.setNumThreads(n)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


@contextmanager
def thread_limits(n: int) -> Iterator[None]:
    """The caps of :func:`limit_threads` for a block of this process, restored after it."""
    from threadpoolctl import threadpool_limits
    import cv2

    old_env = {v: os.environ.get(v) for v in THREAD_ENV}
    old_cv = cv2.getNumThreads()
    torch = sys.modules.get("torch")
    old_torch = torch.get_num_threads() if torch is not None else None
    with threadpool_limits(n):
        try:
            for var in THREAD_ENV:
                os.environ[var] = str(n)
            cv2.setNumThreads(n)
            if torch is not None:
                torch.set_num_threads(n)
            yield
        finally:
            for var, value in old_env.items():
                if value is None:
                    os.environ.pop(var, None)
                else:
                    os.environ[var] = value
            cv2.setNumThreads(old_cv)
            if torch is not None and old_torch is not None:
                torch.set_num_threads(old_torch)


@dataclass(frozen=True)
class StageJob:
    """One stage run, ready to start: what :func:`~megovista_core.stage.run_stage` takes.

    Attributes:
        spec, params, inputs: the stage, its parameters and what it reads.
        folder: its artifact folder.
        key: its input hash.
        progress: its progress callback (called in this process).
    """

    spec: StageSpec
    params: Params
    inputs: StageInputs
    folder: Path
    key: str
    progress: Progress = silent

    def run_here(self, cpus: int | None = None) -> StageRun:
        """Run in this process (with ``cpus``, under :func:`thread_limits`)."""
        if cpus is None:
            return run_stage(self.spec, self.params, self.inputs, self.folder, self.key, self.progress)
        with thread_limits(cpus):
            return run_stage(self.spec, self.params, self.inputs, self.folder, self.key, self.progress,
                             cpus=cpus)


def _rebuild_error(cls: type, text: str, tb: str) -> BaseException:
    e = RuntimeError(f"{cls.__name__}: {text}")
    e.add_note(f"in the stage process:\n{tb}")
    return e


def _portable(e: BaseException, tb: str) -> bytes:
    """The exception pickled with the child's traceback as a note, or a RuntimeError naming it
    when it does not survive pickling."""
    try:
        e.add_note(f"in the stage process:\n{tb}")
        data = pickle.dumps(e)
        pickle.loads(data)
        return data
    except Exception:
        return pickle.dumps(_rebuild_error(type(e), str(e), tb))


def _stage_process(payload: bytes, cpus: int, events: Any) -> None:
    """The body of a stage process: cap the threads, then unpickle the job (its imports) and run it."""
    limit_threads(cpus)
    spec, params, inputs, folder, key = pickle.loads(payload)

    def progress(fraction: float, message: str = "") -> None:
        events.put(("progress", float(fraction), str(message)))

    try:
        run = run_stage(spec, params, inputs, folder, key, progress, cpus=cpus)
    except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
        events.put(("error", _portable(e, traceback.format_exc())))
        return
    events.put(("done", run))


class StageProcess:
    """A stage run in a process of its own, with ``cpus`` threads (forked from the
    ``forkserver``, a single-threaded process that only imported the stage modules: no locks
    or thread pools of this process are copied).

    Args:
        job: the run.
        cpus: its share of the budget.
    """

    def __init__(self, job: StageJob, cpus: int) -> None:
        self.job, self.cpus = job, cpus
        ctx = _context()
        self._events = ctx.Queue()
        payload = pickle.dumps((job.spec, job.params, job.inputs, job.folder, job.key))
        self._proc = ctx.Process(target=_stage_process, args=(payload, cpus, self._events), daemon=True,
                                 name=f"megovista-stage-{job.spec.name}")
        self._stopped = threading.Event()

    def start(self) -> "StageProcess":
        self._proc.start()
        return self

    def wait(self) -> StageRun:
        """Forward the progress reports to the job's callback until the run ends; its result.

        Raises:
            whatever the stage raised (with its traceback in the process as a note), or
            ``RuntimeError`` when the process died without a word; what the progress callback
            raises stops the process and is raised.
        """
        try:
            while True:
                try:
                    kind, *rest = self._events.get(timeout=_POLL_S)
                except queue_mod.Empty:
                    if not self._proc.is_alive():
                        try:  # a last message may have landed as it exited
                            kind, *rest = self._events.get(timeout=_POLL_S)
                        except queue_mod.Empty:
                            code = self._proc.exitcode
                            why = "was stopped" if self._stopped.is_set() else f"died (exit code {code})"
                            raise RuntimeError(f"the process of stage {self.job.spec.name} {why}") from None
                    else:
                        continue
                if kind == "progress":
                    self.job.progress(*rest)
                elif kind == "done":
                    self._proc.join()
                    return rest[0]
                else:
                    self._proc.join()
                    raise pickle.loads(rest[0])
        except BaseException:
            if not self._stopped.is_set():
                self.stop()
            raise

    def stop(self) -> None:
        """Stop the process (if it runs) and remove the temporary folder it leaves behind."""
        self._stopped.set()
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        pid = self._proc.pid
        folder = self.job.folder
        if pid is not None and folder.parent.is_dir():
            for tmp in folder.parent.glob(f"{folder.name}.tmp-{pid}-*"):
                shutil.rmtree(tmp, ignore_errors=True)


def run_stage_isolated(spec: StageSpec, params: Params, inputs: StageInputs, folder: Path, key: str,
                       progress: Progress = silent, *, cpus: int) -> StageRun:
    """:func:`~megovista_core.stage.run_stage` in a process of its own with ``cpus`` threads,
    blocking, with the same arguments (a finished folder is reused here, with no process); see
    :class:`StageProcess`. What ``progress`` raises stops the process and is raised."""
    folder = Path(folder)
    if read_manifest(folder) is not None:
        return run_stage(spec, params, inputs, folder, key, progress)
    return StageProcess(StageJob(spec, params, inputs, folder, key, progress), cpus).start().wait()


def _independent_pair(order: tuple[str, ...], deps: Mapping[str, tuple[str, ...]]) -> bool:
    """Whether two of the stages depend on each other neither directly nor not (so may run at once)."""
    above: dict[str, set[str]] = {}
    for n in order:
        above[n] = set(deps[n]).union(*(above[d] for d in deps[n] if d in above))
    return any(b not in above[a] and a not in above[b] for i, a in enumerate(order) for b in order[i + 1:])


def _warm_forkserver() -> None:
    """Start the forkserver (its imports take seconds) while the first stage runs here."""
    if _context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def _shares(free: int, k: int) -> list[int]:
    """``free`` CPUs split over ``k`` stages, the remainder to the first ones."""
    base, extra = divmod(free, k)
    return [base + (i < extra) for i in range(k)]


def run_stages(order: tuple[str, ...], deps: Mapping[str, tuple[str, ...]], jobs: Mapping[str, StageJob],
               cpus: int) -> dict[str, StageRun]:
    """Run the jobs, each once its ``deps`` are done, within ``cpus`` CPUs.

    A ready stage starts while CPUs are free: alone (nothing else running or starting) in this
    process with every free CPU, otherwise in a :class:`StageProcess` with its share; a stage
    whose folder is finished is reused here at once. Ties go in ``order``.

    Args:
        order: the stages, dependencies first (the plan's order).
        deps: stage -> the stages it waits for.
        jobs: stage -> its run.
        cpus: the budget (>= 1).

    Returns:
        stage -> its run, in ``order``.

    Raises:
        the first failure, a :class:`~megovista_core.errors.MegovistaError` with ``stage`` set
        to the stage that raised it; the stages running beside it are stopped.
    """
    done: dict[str, StageRun] = {}
    pending = list(order)
    running: dict[Future, tuple[str, int, StageProcess]] = {}
    pool = ThreadPoolExecutor(max(1, cpus), thread_name_prefix="megovista-stage")

    def named(name: str, e: BaseException) -> BaseException:
        if isinstance(e, MegovistaError):
            e.stage = name  # type: ignore[attr-defined]
        return e

    if cpus > 1 and _independent_pair(order, deps):
        threading.Thread(target=_warm_forkserver, daemon=True, name="megovista-forkserver").start()
    try:
        while pending or running:
            ready = [n for n in pending if all(d in done for d in deps[n])]
            reusable = [n for n in ready if read_manifest(jobs[n].folder) is not None]
            if reusable:
                for n in reusable:
                    done[n] = jobs[n].run_here()
                    pending.remove(n)
                continue
            free = cpus - sum(share for _, share, _ in running.values())
            if ready and free > 0:
                starting = ready[:free]
                if not running and len(starting) == 1:
                    n = starting[0]
                    try:
                        done[n] = jobs[n].run_here(free)
                    except BaseException as e:
                        raise named(n, e)
                    pending.remove(n)
                    continue
                for n, share in zip(starting, _shares(free, len(starting))):
                    proc = StageProcess(jobs[n], share).start()
                    running[pool.submit(proc.wait)] = (n, share, proc)
                    pending.remove(n)
                continue
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: order.index(running[f][0])):
                n = running.pop(fut)[0]
                try:
                    done[n] = fut.result()
                except BaseException as e:
                    raise named(n, e)
    finally:
        for _, _, proc in running.values():
            proc.stop()
        pool.shutdown(wait=True)
    return {n: done[n] for n in order}
