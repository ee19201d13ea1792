"""The stage graph (DESIGN 3) and the in-process runner used by embedded mode.

A stage is a function ``run(params, inputs, workdir, progress) -> StageResult`` on local
files and typed parameters; it knows nothing of queues, object stores or databases. Each
stage's artifacts live in ``{root}/{stage}/{input_hash}/`` with ``manifest.json`` written
last; a stage whose manifest exists for its input hash is skipped, so re-runs resume and
restart-from-stage reuses what was done. The input hash covers the software version, the
stage's parameters, the recording's content hash, user inputs and the hashes of the stages
it depends on.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import threading
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from megovista_core import __version__
from megovista_core.errors import InputError, MegovistaError
from megovista_core.progress import Progress, silent

MANIFEST = "manifest.json"


@dataclass
class StageInputs:
    """What a stage reads.

    Attributes:
        recording: the recording (MCAP) path.
        deps: stage name -> artifact folder of each dependency.
        user: optional user inputs by name (``detections``, ``mano_dir``, ``stereo_onnx``) -> path.
        hashes: content hashes of the recording (``recording``) and of the user inputs.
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


@dataclass(frozen=True)
class StageSpec:
    """A node of the stage graph.

    Attributes:
        name: stage name (also its queue name in the service).
        deps: names of the stages whose artifacts it reads.
        run: the stage function.
        params_type: the dataclass of its parameters.
        user_inputs: names of optional user inputs it reads.
        publishes: (artifact path, label path) pairs copied into the label folder (DESIGN 4.4);
            a folder is copied whole.
    """

    name: str
    deps: tuple[str, ...]
    run: StageFn
    params_type: type
    user_inputs: tuple[str, ...] = ()
    publishes: tuple[tuple[str, str], ...] = ()


_REGISTRY: dict[str, StageSpec] = {}
STAGE_ORDER = ("ingest", "head", "detect", "depth", "mano", "qc")


def register(spec: StageSpec) -> StageSpec:
    """Add a stage to the graph (stages register themselves on import)."""
    _REGISTRY[spec.name] = spec
    return spec


def stages() -> dict[str, StageSpec]:
    """Every available stage, in graph order (imports the stage modules)."""
    _load_builtin_stages()
    return {n: _REGISTRY[n] for n in STAGE_ORDER if n in _REGISTRY}


def _load_builtin_stages() -> None:
    import importlib

    for module in ("megovista_core.ingest", "megovista_core.head.stage", "megovista_core.hands.stage",
                   "megovista_core.depth.stage", "megovista_core.hands.optimise_stage",
                   "megovista_core.qc.stage"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name != module:  # a real import error inside an existing stage module
                raise


def closure(names: list[str] | tuple[str, ...]) -> list[str]:
    """The requested stages plus everything they depend on, in graph order."""
    graph = stages()
    want: set[str] = set()

    def add(n: str) -> None:
        if n not in graph:
            raise InputError(f"unknown or unavailable stage {n!r}; available: {', '.join(graph)}",
                             field="stages")
        if n in want:
            return
        want.add(n)
        for d in graph[n].deps:
            add(d)

    for n in names:
        add(n)
    return [n for n in graph if n in want]


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    """Content hash of a file (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def input_hash(stage: str, params: Any, recording_sha: str, dep_hashes: Mapping[str, str],
               user_hashes: Mapping[str, str]) -> str:
    """The deterministic key of a stage run (first 16 hex digits of a sha256)."""
    payload = json.dumps({"stage": stage, "version": __version__, "params": _jsonable(params),
                          "recording": recording_sha, "deps": dict(sorted(dep_hashes.items())),
                          "user": dict(sorted(user_hashes.items()))}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def read_manifest(folder: Path) -> dict | None:
    p = folder / MANIFEST
    if not p.exists():
        return None
    return json.loads(p.read_text())


@dataclass
class StageRun:
    """The outcome of one stage in a local run."""

    name: str
    input_hash: str
    folder: Path
    skipped: bool
    manifest: dict


def run_stage(spec: StageSpec, params: Any, inputs: StageInputs, folder: Path, key: str,
              progress: Progress = silent) -> StageRun:
    """Run one stage into ``folder`` unless its manifest already exists there.

    The stage writes into a temporary sibling folder, which is renamed into place after
    the manifest is written, so a crash never leaves a folder that looks finished.
    """
    done = read_manifest(folder)
    if done is not None:
        progress(1.0, "reused")
        return StageRun(spec.name, key, folder, True, done)
    tmp = folder.with_name(folder.name + f".tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    with PeakMemory() as mem:
        try:
            result = spec.run(params, inputs, tmp, progress)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    wall = time.perf_counter() - t0
    manifest = {"stage": spec.name, "input_hash": key, "version": __version__,
                "params": _jsonable(params), "deps": {k: str(v) for k, v in inputs.deps.items()},
                "input_sha256": inputs.hashes, "wall_time_s": round(wall, 3), "peak_rss_bytes": mem.peak_bytes,
                "files": result.files, "summary": _jsonable(result.summary)}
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


def run_local(recording: Path, root: Path, names: list[str] | tuple[str, ...], params: Mapping[str, Any],
              user: Mapping[str, Path] | None = None,
              progress_factory: Callable[[str], Progress] | None = None) -> dict[str, StageRun]:
    """Run stages in-process (embedded mode) under ``root/{stage}/{input_hash}/``.

    Args:
        recording: the recording path.
        root: the episode's artifact root.
        names: stages wanted (their dependencies are added).
        params: stage name -> parameters (defaults when missing).
        user: optional user inputs by name.
        progress_factory: stage name -> progress callback.

    Returns:
        stage name -> its run, in graph order.
    """
    graph = stages()
    order = closure(list(names))
    recording = Path(recording)
    if not recording.exists():
        raise InputError(f"recording {recording} does not exist", topic=str(recording))
    rec_sha = file_sha256(recording)
    user = {k: Path(v) for k, v in (user or {}).items() if v is not None}
    user_sha = {k: (file_sha256(p) if p.is_file() else str(p.resolve())) for k, p in user.items()}
    runs: dict[str, StageRun] = {}
    for name in order:
        spec = graph[name]
        p = params.get(name) or spec.params_type()
        deps = {d: runs[d].folder for d in spec.deps}
        mine = {k: v for k, v in user.items() if k in spec.user_inputs}
        key = input_hash(name, p, rec_sha, {d: runs[d].input_hash for d in spec.deps},
                         {k: user_sha[k] for k in mine})
        folder = Path(root) / name / key
        progress = progress_factory(name) if progress_factory else silent
        try:
            hashes = {"recording": rec_sha, **{k: user_sha[k] for k in mine}}
            runs[name] = run_stage(spec, p, StageInputs(recording, deps, mine, hashes), folder, key,
                                   progress)
        except MegovistaError as e:
            e.stage = name  # type: ignore[attr-defined]
            raise
    return runs


def publish_labels(runs: Mapping[str, StageRun], out: Path,
                   graph: Mapping[str, StageSpec] | None = None) -> Path:
    """Copy the stages' published artifacts into the label folder and write its manifest.

    Args:
        runs: stage name -> its run.
        out: the label folder.
        graph: the stage specs (default: the registry).

    Returns:
        The path of ``out/manifest.json``.
    """
    graph = stages() if graph is None else graph
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, run in runs.items():
        for src_rel, dst_rel in graph[name].publishes:
            src = run.folder / src_rel
            dst = out / dst_rel
            if not src.exists():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.is_dir():
                if dst.exists():
                    shutil.rmtree(dst)
                shutil.copytree(src, dst)
            else:
                shutil.copy2(src, dst)
    inputs: dict[str, str] = {}
    for r in runs.values():
        inputs.update(r.manifest.get("input_sha256", {}))
    manifest = {
        "software": {"name": "megovista", "version": __version__},
        "input_sha256": inputs,
        "stages": {name: {"input_hash": r.input_hash, "reused": r.skipped,
                          "wall_time_s": r.manifest.get("wall_time_s"),
                          "peak_rss_bytes": r.manifest.get("peak_rss_bytes"),
                          "params": r.manifest.get("params"), "summary": r.manifest.get("summary")}
                   for name, r in runs.items()},
    }
    path = out / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path
