"""Real Celery optimizer-worker subprocesses for the integration tests.

Each worker runs ``python -m services.optimizer_worker.worker_commands worker`` in its own
session (process group) with ``OMP_NUM_THREADS=1``; it is stopped, or SIGKILLed on purpose, as a
whole group, by pid. Its log goes to a file the tests read to see what it did.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path

import pytest

from shared.schemas.gait import SolverOptions

REPO_ROOT = Path(__file__).resolve().parents[2]


class WorkerProcess:
    """One ``gaitpref worker`` subprocess (a Celery main process and its pool)."""

    def __init__(
        self,
        *,
        broker_url: str,
        name: str,
        log_path: Path,
        concurrency: int = 1,
        solver_options: SolverOptions | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.broker_url = broker_url
        self.name = name
        self.log_path = log_path
        self.concurrency = concurrency
        self.solver_options = solver_options or SolverOptions()
        self.extra_env = env or {}
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> WorkerProcess:
        env = dict(os.environ)
        env.update(
            OMP_NUM_THREADS="1",
            OPENBLAS_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            GAITPREF_SOLVER_OPTIONS=self.solver_options.model_dump_json(),
            GAITPREF_WORKER_LOG_LEVEL="INFO",
        )
        env.update(self.extra_env)
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [
                sys.executable, "-m", "services.optimizer_worker.worker_commands", "worker",
                "--concurrency", str(self.concurrency),
                "--broker", self.broker_url,
                "--hostname", f"{self.name}@localhost",
            ],
            cwd=REPO_ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_ready(self, *, timeout_s: float = 120.0) -> WorkerProcess:
        """Wait until the worker is consuming and every pool process built its NLP."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.log()
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"worker {self.name} exited early:\n{text[-3000:]}")
            if " ready." in text and text.count("built NLP") >= self.concurrency:
                return self
            time.sleep(0.1)
        raise TimeoutError(f"worker {self.name} not ready in {timeout_s} s:\n{self.log()[-3000:]}")

    def received(self) -> list[str]:
        """Task ids this worker has taken from the queue, in order."""
        return re.findall(r"Task gaitpref\.solve_gait\[([0-9a-f-]+)\] received", self.log())

    def received_at(self, task_id: str) -> float | None:
        """Wall-clock time [s since the epoch] this worker took ``task_id`` (last time)."""
        pattern = (
            r"\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}): INFO/MainProcess\] "
            rf"Task gaitpref\.solve_gait\[{re.escape(task_id)}\] received"
        )
        stamps = re.findall(pattern, self.log())
        if not stamps:
            return None
        return datetime.strptime(stamps[-1], "%Y-%m-%d %H:%M:%S,%f").timestamp()

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the worker's whole process group (main process and pool)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            return

    def stop(self, *, timeout_s: float = 15.0) -> None:
        """Warm shutdown (SIGTERM to the group), SIGKILL if it lingers; reap by pid."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
                self.proc.wait(timeout=10)
        # Pool processes outlive a killed main process briefly: make sure the group is gone.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc = None


def _factory(logdir: Path, workers: list[WorkerProcess]) -> Callable[..., WorkerProcess]:
    def make(
        broker_url: str,
        *,
        concurrency: int = 1,
        solver_options: SolverOptions | None = None,
        env: dict[str, str] | None = None,
        wait: bool = True,
    ) -> WorkerProcess:
        name = f"w{len(workers)}-{os.getpid()}"
        worker = WorkerProcess(
            broker_url=broker_url,
            name=name,
            log_path=logdir / f"{name}.log",
            concurrency=concurrency,
            solver_options=solver_options,
            env=env,
        )
        workers.append(worker)
        worker.start()
        if wait:
            worker.wait_ready()
        return worker

    return make


@pytest.fixture
def worker_factory(tmp_path: Path) -> Iterator[Callable[..., WorkerProcess]]:
    """Start real worker subprocesses; every one is stopped (by pid / process group) afterwards."""
    workers: list[WorkerProcess] = []
    try:
        yield _factory(tmp_path, workers)
    finally:
        for worker in workers:
            worker.stop()


@pytest.fixture(scope="module")
def module_worker_factory(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Callable[..., WorkerProcess]]:
    """Like :func:`worker_factory`, for workers shared by the tests of one module."""
    workers: list[WorkerProcess] = []
    try:
        yield _factory(tmp_path_factory.mktemp("workers"), workers)
    finally:
        for worker in workers:
            worker.stop()
