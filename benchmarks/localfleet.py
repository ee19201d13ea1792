"""A fleet on one machine: real ``megovista worker`` and ``megovista beat`` processes.

Used by the integration tests and the throughput benchmark: each process is started with the
``MEGOVISTA_*`` variables of one :class:`~services.settings.ServiceSettings`, in its own process
group so a test can kill a whole worker (parent and pool children) the way a lost machine dies.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.settings import ServiceSettings

REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass
class FleetProcess:
    name: str
    process: subprocess.Popen
    log_path: Path

    def alive(self) -> bool:
        return self.process.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Signal the whole process group (a worker and its pool children)."""
        if self.alive():
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                pass
        self.process.wait(30)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


@dataclass
class LocalFleet:
    """Start and stop service processes for ``settings``.

    Args:
        settings: what every process is given.
        log_dir: where each process's output goes.
        extra_env: more environment (``PYTHONPATH`` for a test graph, for instance).
    """

    settings: ServiceSettings
    log_dir: Path
    extra_env: dict[str, str] = field(default_factory=dict)
    processes: list[FleetProcess] = field(default_factory=list)

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MEGOVISTA_")}
        env.update(self.settings.to_env())
        path = [str(REPO_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])
        env["PYTHONPATH"] = os.pathsep.join(path)
        env.update(self.extra_env)
        return env

    def _start(self, name: str, args: list[str]) -> FleetProcess:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{name}.log"
        log = open(log_path, "ab")
        p = subprocess.Popen([sys.executable, "-m", "megovista_core.cli", *args], cwd=str(REPO_ROOT),
                             env=self.env(), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True)
        log.close()
        proc = FleetProcess(name, p, log_path)
        self.processes.append(proc)
        return proc

    def start_worker(self, name: str, queues: str | None = None, concurrency: int = 1) -> FleetProcess:
        args = ["worker", "-n", f"{name}@%h", "-c", str(concurrency)]
        if queues:
            args += ["-Q", queues]
        return self._start(name, args)

    def start_beat(self, name: str = "beat") -> FleetProcess:
        return self._start(name, ["beat", "--schedule", str(self.log_dir / f"{name}-schedule")])

    def wait_ready(self, proc: FleetProcess, timeout_s: float = 60.0, marker: str = "ready.") -> None:
        """Wait until a worker logs Celery's ``ready.`` line (or beat its start)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not proc.alive():
                raise RuntimeError(f"{proc.name} exited ({proc.process.returncode}):\n{proc.log()[-3000:]}")
            if marker in proc.log():
                return
            time.sleep(0.1)
        raise RuntimeError(f"{proc.name} not ready after {timeout_s} s:\n{proc.log()[-3000:]}")

    def stop_all(self) -> None:
        for p in self.processes:
            if p.alive():
                p.kill(signal.SIGTERM)
        self.processes.clear()
