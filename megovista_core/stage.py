"""The stage contract (DESIGN 2-3): what a stage declares, and how one stage run is executed.

A stage is a module that registers a :class:`StageSpec`: its name, the stages it depends on,
its typed :class:`~megovista_core.params.Params`, the user inputs it reads
(:class:`UserInput`, hashed by content), the files it reads from its dependencies and the files
it writes (each name defined once, in the module that writes it), what it publishes into the
label folder, and optional named parameter presets (hloc's ``confs``). Its function is
``run(params, inputs, workdir, progress) -> StageResult`` on local files; it knows nothing of
queues, object stores or databases.

:func:`run_stage` is the one executor of a stage run, used by the in-process runner
(:mod:`megovista_core.pipeline`) and by every service worker: it writes into a temporary sibling
of ``{root}/{stage}/{input_hash}/``, checks the declared outputs, writes ``manifest.json`` last
and renames the folder into place, so a crash never leaves a folder that looks finished and a
folder with a manifest is reused. The manifest records the run's profile: when it started and
finished (UTC), its wall time, the CPU time of the process (user + system, every thread), the
images it decoded and the CPU time their decoding took
(:data:`~megovista_core.recording.reader.DECODES`), and the peak resident memory.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import resource
import shutil
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

from megovista_core import __version__
from megovista_core.errors import InputError
from megovista_core.params import Params, to_plain
from megovista_core.progress import Progress, silent

MANIFEST = "manifest.json"
# The built-in stage modules (each registers its spec on import). The order of the graph comes
# from the declared dependencies, not from this list; plug-in stages register through the
# ``megovista.stages`` entry-point group.
BUILTIN_STAGE_MODULES = ("megovista_core.ingest", "megovista_core.head.stage", "megovista_core.detect.stage",
                         "megovista_core.depth.stage", "megovista_core.mano.stage", "megovista_core.qc.stage")
STAGE_ENTRY_POINTS = "megovista.stages"


@dataclass(frozen=True, kw_only=True)
class UserInput:
    """An input a stage reads besides the recording and its dependencies' folders.

    Attributes:
        name: the input's name (``detections``, ``mano_dir``, ...): the CLI's flag
            ``--{name with dashes}``, the upload's ``PUT /v1/episodes/{id}/inputs/{name}``.
        kind: ``file`` or ``dir``.
        source: ``upload`` — comes with an episode (the CLI flag, or an upload before commit);
            ``plugin`` — a model the deployment supplies (the CLI flag, or a worker setting
            ``MEGOVISTA_{NAME}``), never uploaded.
        help: one line for ``--help`` and the API docs.
        check: ``(path, recording) -> None``, raising :class:`InputError` naming what is wrong;
            run before any stage (the CLI) or at commit (the service).
    """

    name: str
    kind: Literal["file", "dir"]
    source: Literal["upload", "plugin"]
    help: str
    check: Callable[[Path, Path], None] | None = None

    def validate(self, path: Path, recording: Path) -> None:
        """Check ``path`` is this input (exists, right kind, ``check`` passes)."""
        path = Path(path)
        ok = path.is_file() if self.kind == "file" else path.is_dir()
        if not ok:
            raise InputError(f"{self.name}: {path} is not an existing {self.kind}", field=self.name)
        if self.check is not None:
            self.check(path, recording)


@dataclass
class StageInputs:
    """What a stage reads.

    Attributes:
        recording: the recording (MCAP) path.
        deps: stage name -> artifact folder of each dependency.
        user: user inputs the stage declared and was given, by name -> path.
        hashes: content hashes of the recording (``recording``) and of those user inputs.
    """

    recording: Path
    deps: dict[str, Path] = field(default_factory=dict)
    user: dict[str, Path] = field(default_factory=dict)
    hashes: dict[str, str] = field(default_factory=dict)


@dataclass
class StageResult:
    """What a stage reports besides its files.

    Attributes:
        files: artifact file names written in the workdir (relative).
        summary: small JSON-serialisable facts for the manifest and the dashboard.
    """

    files: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


StageFn = Callable[[Any, StageInputs, Path, Progress], StageResult]


@dataclass(frozen=True, kw_only=True)
class StageSpec:
    """A node of the stage graph.

    Attributes:
        name: stage name (also its queue name in the service).
        deps: names of the stages whose artifacts it reads.
        run: the stage function.
        params_type: its :class:`Params` dataclass.
        inputs: the user inputs it reads.
        reads: ``(stage, file)`` pairs it reads from its dependencies' folders; each must be
            among that stage's ``writes`` (checked when a plan is made).
        writes: the files (or folders) it always writes (checked after each run).
        publishes: (artifact path, label path) pairs copied into the label folder (DESIGN 4.4);
            a folder is copied whole, a missing optional artifact is skipped.
        presets: named parameter overrides (``{"preset": NAME}`` in a stage's params).
    """

    name: str
    deps: tuple[str, ...]
    run: StageFn
    params_type: type[Params]
    inputs: tuple[UserInput, ...] = ()
    reads: tuple[tuple[str, str], ...] = ()
    writes: tuple[str, ...] = ()
    publishes: tuple[tuple[str, str], ...] = ()
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (isinstance(self.params_type, type) and issubclass(self.params_type, Params)):
            raise TypeError(f"stage {self.name}: params_type must be a Params dataclass")
        for dep, _ in self.reads:
            if dep not in self.deps:
                raise TypeError(f"stage {self.name} reads from {dep}, which is not one of its deps")

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(u.name for u in self.inputs)


_REGISTRY: dict[str, StageSpec] = {}


def register(spec: StageSpec) -> StageSpec:
    """Add a stage to the graph (stage modules register themselves on import)."""
    _REGISTRY[spec.name] = spec
    return spec


def registered_stages() -> dict[str, StageSpec]:
    """Every registered stage (built-in and plug-in), in registration order."""
    for module in BUILTIN_STAGE_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:  # a real import error inside an existing stage module
                raise
    for ep in entry_points(group=STAGE_ENTRY_POINTS):
        ep.load()
    # Built-in stages in their modules' order, then plug-ins by name: the same in every process,
    # whichever stage module happened to be imported first (stage modules import each other).
    rank = {m: i for i, m in enumerate(BUILTIN_STAGE_MODULES)}
    key = lambda s: (rank.get(s.run.__module__, len(rank)), s.name)  # noqa: E731
    return {s.name: s for s in sorted(_REGISTRY.values(), key=key)}


def content_sha256(path: Path, chunk: int = 1 << 20) -> str:
    """Content hash (hex) of a file, or of a folder's files (their relative paths and bytes)."""
    path = Path(path)
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for p in files:
        if p != path:
            h.update(p.relative_to(path).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            while b := f.read(chunk):
                h.update(b)
    return h.hexdigest()


def read_manifest(folder: Path) -> dict | None:
    p = Path(folder) / MANIFEST
    if not p.exists():
        return None
    return json.loads(p.read_text())


@dataclass
class StageRun:
    """The outcome of one stage run.

    Attributes:
        name: the stage.
        input_hash: its key (the folder's name).
        folder: its artifact folder.
        skipped: True when a finished folder was reused.
        manifest: the folder's ``manifest.json``.
    """

    name: str
    input_hash: str
    folder: Path
    skipped: bool
    manifest: dict


def process_cpu_s() -> float:
    """CPU seconds (user + system) this process has used so far, all its threads."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def utc_now() -> str:
    """The current time, ISO 8601 in UTC with microseconds (the manifests' timestamps)."""
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def run_stage(spec: StageSpec, params: Params, inputs: StageInputs, folder: Path, key: str,
              progress: Progress = silent, *, cpus: int | None = None) -> StageRun:
    """Run one stage into ``folder`` unless its manifest already exists there.

    Args:
        spec, params, inputs: the stage, its parameters and what it reads.
        folder: its artifact folder ``{root}/{stage}/{input_hash}``.
        key: its input hash.
        progress: its progress callback.
        cpus: the CPU share the caller gave the run (recorded in the manifest; ``None``: not
            limited by the caller). The CPU and decode times are the process's, so they are the
            stage's own only when no other stage runs in the same process at the same time
            (the local runner runs concurrent stages in processes of their own).

    Raises:
        whatever the stage raises (nothing is left behind); ``RuntimeError`` when the stage did
        not write a file it declares in ``writes`` (a bug in the stage).
    """
    folder = Path(folder)
    done = read_manifest(folder)
    if done is not None:
        progress(1.0, "reused")
        return StageRun(spec.name, key, folder, True, done)
    tmp = folder.with_name(folder.name + f".tmp-{os.getpid()}-{threading.get_ident()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    from megovista_core.recording.reader import DECODES  # the reader imports OpenCV

    started = utc_now()
    t0 = time.perf_counter()
    cpu0 = process_cpu_s()
    images0, decode0 = DECODES.snapshot()
    with PeakMemory() as mem:
        try:
            result = spec.run(params, inputs, tmp, progress)
            missing = [w for w in spec.writes if not (tmp / w).exists()]
            if missing:
                raise RuntimeError(f"stage {spec.name} did not write {', '.join(missing)}")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    wall = time.perf_counter() - t0
    cpu = process_cpu_s() - cpu0
    images1, decode1 = DECODES.snapshot()
    manifest = {"stage": spec.name, "input_hash": key, "version": __version__,
                "params": to_plain(params), "deps": {k: str(v) for k, v in inputs.deps.items()},
                "inputs": {k: str(v) for k, v in inputs.user.items()},
                "input_sha256": inputs.hashes, "started_at": started, "finished_at": utc_now(),
                "wall_time_s": round(wall, 3), "cpu_time_s": round(cpu, 3), "cpus": cpus,
                "decode": {"images": images1 - images0, "cpu_s": round(decode1 - decode0, 3)},
                "peak_rss_bytes": mem.peak_bytes, "files": result.files, "summary": to_plain(result.summary)}
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)
    progress(1.0, "done")
    return StageRun(spec.name, key, folder, False, manifest)


class PeakMemory:
    """Peak resident memory (bytes) of this process while the block runs, sampled every 20 ms."""

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def rss_bytes() -> int:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError):
            import resource

            return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.peak_bytes = max(self.peak_bytes, self.rss_bytes())
            self._stop.wait(self.interval_s)

    def __enter__(self) -> "PeakMemory":
        self.peak_bytes = self.rss_bytes()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak_bytes = max(self.peak_bytes, self.rss_bytes())
