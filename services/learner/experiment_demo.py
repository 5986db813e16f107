"""``gaitpref demo``: the whole product loop embedded on one machine, no pre-started services.

Wiring (every process started here is stopped here, by pid):

* a ``redis-server`` subprocess on a free 127.0.0.1 port, without persistence, in a temporary
  directory: broker and result backend of the workers, the gait cache and the experiment store;
* one Celery optimizer worker subprocess (``python -m services.optimizer_worker.worker_commands
  worker --concurrency 1``, ``OMP_NUM_THREADS=1``) on that Redis;
* in this process, each on its own zenoh session: the robot bridge (a zenoh router on a free
  loopback port, multicast scouting off), the simulated AMBER-3M controller (client), the
  experiment service (client) and a simulated operator (client) whose hidden utility over the
  action space answers each prompt with probit noise, over the same preference key any operator
  client uses.

:class:`LocalRedis`, :class:`WorkerSubprocess`, :class:`EmbeddedRobot` and
:class:`SimulatedOperator` are reused by the end-to-end test.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from shared.action_space import ActionSpace
from shared.errors import ServiceUnavailableError
from shared.schemas.experiment import (
    ExperimentRecord,
    ExperimentState,
    Preference,
    PreferenceAck,
    PreferencePair,
)

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop_pid(proc: subprocess.Popen[bytes], *, group: bool, timeout_s: float = 15.0) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            if group:
                os.killpg(proc.pid, signal.SIGTERM)
            else:
                os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                if group:
                    os.killpg(proc.pid, signal.SIGKILL)
                else:
                    os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    if group:  # pool processes may outlive their main process briefly
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)


class LocalRedis:
    """A ``redis-server`` subprocess on a free loopback port (no persistence).

    Raises:
        ServiceUnavailableError: ``redis-server`` is not installed or does not start.
    """

    def __init__(self, workdir: Path) -> None:
        binary = shutil.which("redis-server")
        if binary is None:
            raise ServiceUnavailableError(
                "redis-server not found. Fix: apt-get install redis-server (scripts/test.sh "
                "does it)"
            )
        self.binary = binary
        self.workdir = workdir
        self.port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, *, timeout_s: float = 10.0) -> LocalRedis:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.workdir),
             "--logfile", str(self.workdir / "redis.log")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                break
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2) as s:
                    s.sendall(b"PING\r\n")
                    if s.recv(16).startswith(b"+PONG"):
                        return self
            except OSError:
                pass
            time.sleep(0.02)
        self.stop()
        raise ServiceUnavailableError(
            f"redis-server did not start on port {self.port}: see {self.workdir / 'redis.log'}"
        )

    def stop(self) -> None:
        if self.proc is not None:
            _stop_pid(self.proc, group=False)
            self.proc = None


class WorkerSubprocess:
    """One Celery optimizer worker subprocess (its own process group, ``OMP_NUM_THREADS=1``)."""

    def __init__(self, broker_url: str, log_path: Path, *, concurrency: int = 1,
                 env: dict[str, str] | None = None) -> None:
        self.broker_url = broker_url
        self.log_path = log_path
        self.concurrency = concurrency
        self.extra_env = env or {}
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self) -> WorkerSubprocess:
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
                   PYTHONUNBUFFERED="1", GAITPREF_WORKER_LOG_LEVEL="INFO")
        env.update(self.extra_env)
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.optimizer_worker.worker_commands", "worker",
                 "--concurrency", str(self.concurrency), "--broker", self.broker_url,
                 "--hostname", f"demo-{os.getpid()}-{free_port()}@localhost"],
                cwd=REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def wait_ready(self, *, timeout_s: float = 180.0) -> WorkerSubprocess:
        """Wait until the worker consumes and every pool process built its NLP."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.log()
            if self.proc is not None and self.proc.poll() is not None:
                raise ServiceUnavailableError(f"the worker exited early:\n{text[-2000:]}")
            if " ready." in text and text.count("built NLP") >= self.concurrency:
                return self
            time.sleep(0.1)
        raise ServiceUnavailableError(f"the worker was not ready in {timeout_s:g} s")

    def stop(self) -> None:
        if self.proc is not None:
            _stop_pid(self.proc, group=True)
            self.proc = None


@dataclass
class EmbeddedRobot:
    """The robot bridge (a zenoh router) and the simulated robot, in this process."""

    endpoint: str
    robot_id: str
    stack: ExitStack = field(default_factory=ExitStack)

    @classmethod
    @contextmanager
    def running(cls, *, robot_id: str = "amber3m-sim", real_time_factor: float = 0.0
                ) -> Iterator[EmbeddedRobot]:
        from services.robot_bridge.bridge import Bridge
        from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
        from services.robot_bridge.sim_robot import SimRobot
        from services.robot_bridge.transport import open_session

        endpoint = f"tcp/127.0.0.1:{free_port()}"
        bs = BridgeSettings(robot_id=robot_id, listen=[endpoint])
        rs = SimRobotSettings(robot_id=robot_id, connect=[endpoint],
                              real_time_factor=real_time_factor)
        with ExitStack() as stack:
            bsess = stack.enter_context(open_session(bs.zenoh))
            stack.enter_context(Bridge(bsess, bs))
            rsess = stack.enter_context(open_session(rs.zenoh))
            stack.enter_context(SimRobot(rsess, rs))
            yield cls(endpoint=endpoint, robot_id=robot_id, stack=stack)


FloatArray = npt.NDArray[np.float64]


class HiddenUtility:
    """A smooth unimodal utility over the action space, hidden from the learner.

    ``U(a) = exp(-0.5 |(n(a) - n(a0)) / w|^2)`` in normalized coordinates ``n`` (each range
    mapped to [0, 1]), optimum ``a0`` and widths ``w`` (>= 0.3 of each range) drawn from the
    seed. :meth:`normalized` is the benchmark's metric: ``(U(a) - min U) / (max U - min U)``
    over the grid.
    """

    def __init__(self, space: ActionSpace, *, random_seed: int = 0,
                 optimum: FloatArray | None = None) -> None:
        rng = np.random.default_rng(random_seed)
        self.space = space
        self.optimum = (np.asarray(optimum, dtype=float) if optimum is not None
                        else space.random_grid_actions(rng, 1)[0])
        self.widths = rng.uniform(0.3, 0.6, size=space.dim)
        grid_u = self(space.grid())
        self._lo, self._hi = float(np.min(grid_u)), float(np.max(grid_u))

    def __call__(self, actions: npt.ArrayLike) -> FloatArray:
        x = np.atleast_2d(np.asarray(actions, dtype=float))
        z = (self.space.normalized(x) - self.space.normalized(self.optimum[None, :])) / self.widths
        return np.asarray(np.exp(-0.5 * np.sum(z**2, axis=1)), dtype=float)

    def normalized(self, action: npt.ArrayLike) -> float:
        return float((self(action)[0] - self._lo) / (self._hi - self._lo))


class SimulatedOperator:
    """Answers every prompt of one experiment from a hidden utility, with probit noise.

    For each ``awaiting_preference`` state it compares the walking gaits pairwise:
    ``P(a > b) = Phi((U(a) - U(b)) / (sqrt(2) noise))``, and sends the pairs (or "no
    preference" when every difference is below ``tie_threshold``) as a :class:`Preference` on
    the experiment's preference key, like any client.

    Args:
        client: an open :class:`services.learner.experiment_node.ExperimentClient`.
        utility: the hidden utility.
        noise: probit noise [utility].
        random_seed: seed of the answers' noise.
        answer: optional override ``answer(state) -> Preference | None`` (None = skip).
        delay_s: time taken to judge, as a person would [s].
    """

    def __init__(self, client: Any, utility: HiddenUtility, *, noise: float = 0.02,
                 tie_threshold: float = 1e-4, random_seed: int = 0,
                 answer: Callable[[ExperimentState], Preference | None] | None = None,
                 delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.client = client
        self.utility = utility
        self.noise = noise
        self.tie_threshold = tie_threshold
        self.rng = np.random.default_rng(random_seed)
        self.answer_fn = answer
        self.answered: dict[int, Preference] = {}
        self.acks: list[PreferenceAck] = []
        self._queue: queue.Queue[ExperimentState | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="sim-operator", daemon=True)
        self.failures: list[str] = []

    def start(self) -> SimulatedOperator:
        self.client.on_state(self._queue.put)
        self._thread.start()
        return self

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=15)

    def __enter__(self) -> SimulatedOperator:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def judge(self, state: ExperimentState) -> Preference:
        """The noisy preference of this operator on the prompt ``state``."""
        actions = {s.slot: s.action for s in state.slots}
        u = {slot: float(self.utility(actions[slot])[0]) for slot in state.judge}
        pairs: list[PreferencePair] = []
        for i, a in enumerate(state.judge):
            for b in state.judge[i + 1:]:
                diff = u[a] - u[b]
                if abs(diff) < self.tie_threshold:
                    continue
                p = 0.5 * (1.0 + math.erf(diff / (2.0 * self.noise)))
                win, lose = (a, b) if self.rng.random() < p else (b, a)
                pairs.append(PreferencePair(winner=win, loser=lose))
        best = max(state.judge, key=lambda s: u[s])
        reason = "utilities " + ", ".join(f"{s}={u[s]:.3f}" for s in state.judge)
        if not pairs:
            return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                              no_preference=True, reason=reason, operator="simulated")
        return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                          pairs=pairs, reason=f"{reason}; best {best}", operator="simulated")

    def _loop(self) -> None:
        while True:
            state = self._queue.get()
            if state is None:
                return
            if state.phase != "awaiting_preference" or state.iteration in self.answered:
                continue
            if self.delay_s > 0:
                time.sleep(self.delay_s)
            pref = self.answer_fn(state) if self.answer_fn is not None else self.judge(state)
            if pref is None:
                continue
            self.answered[state.iteration] = pref
            try:
                self.acks.append(self.client.prefer(pref, timeout_s=30.0))
            except ServiceUnavailableError as exc:
                self.failures.append(str(exc))


@dataclass(frozen=True)
class DemoResult:
    record: ExperimentRecord
    utility: HiddenUtility


def _describe_iteration(record: ExperimentRecord, utility: HiddenUtility) -> str:
    it = record.iterations[-1]
    parts = [f"iteration {it.iteration}:"]
    for t in it.trials:
        if t.summary is not None:
            s = t.summary
            how = (f"walked {s.steps_taken} steps at {s.mean_forward_velocity_mps:.3f} m/s"
                   if s.walked else f"{s.outcome} after {s.steps_taken} steps")
        elif t.solve_status == "failed":
            how = f"solve failed ({t.solve_message[:40]})"
        else:
            how = t.not_run_reason or t.status
        src = "cache" if t.solve_cache_hit else f"{t.solve_wall_time_s or 0:.1f} s solve"
        parts.append(f"  {t.slot} {np.round(t.action, 3).tolist()} ({src}): {how}; "
                     f"U={utility.normalized(t.action):.3f}")
    if it.told is not None:
        if it.told.automatic:
            parts.append("  told automatically (fewer than two gaits walked)")
        elif it.preference is not None and it.preference.no_preference:
            parts.append("  operator: no preference")
        elif it.preference is not None:
            pairs = ", ".join(f"{p.winner} > {p.loser}" for p in it.preference.pairs)
            parts.append(f"  operator: {pairs}")
    if it.a_star is not None:
        parts.append(f"  a* = {np.round(it.a_star, 3).tolist()}  normalized U(a*) = "
                     f"{utility.normalized(it.a_star):.3f}")
    return "\n".join(parts)


def _waits_after_answer(record: ExperimentRecord) -> list[float]:
    """Seconds from each operator answer to the next prompt (solve and trials in between)."""
    its = record.iterations
    out = []
    for a, b in itertools.pairwise(its):
        if a.preference is not None and a.told_at_unix_s and b.awaiting_since_unix_s:
            out.append(b.awaiting_since_unix_s - a.told_at_unix_s)
    return out


def run_demo(
    *,
    iterations: int = 3,
    random_seed: int = 0,
    trial_steps: int = 10,
    real_time_factor: float = 0.0,
    operator_delay_s: float = 0.0,
    presolve_next: bool = False,
    echo: Callable[[str], None] = print,
    workdir: Path | None = None,
) -> DemoResult:
    """Run the embedded system for ``iterations`` iterations; return the stored record.

    Raises:
        ServiceUnavailableError: redis-server missing, or a piece did not start.
    """
    from services.learner.experiment_node import ExperimentClient
    from services.learner.experiment_node import run as run_service
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore
    from services.robot_bridge.settings import ZenohSettings
    from services.robot_bridge.transport import open_session

    space = ActionSpace.paper_default()
    utility = HiddenUtility(space, random_seed=random_seed + 1)
    experiment_id = f"demo-{random_seed}"
    with ExitStack() as stack:
        tmp = workdir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="gp-demo")))
        t0 = time.monotonic()
        rds = LocalRedis(tmp / "redis").start()
        stack.callback(rds.stop)
        echo(f"redis-server pid {rds.proc.pid if rds.proc else '?'} on {rds.url}")
        worker = WorkerSubprocess(rds.url, tmp / "worker.log").start()
        stack.callback(worker.stop)
        echo(f"optimizer worker pid {worker.pid} (log {tmp / 'worker.log'}), building its NLP")
        robot = stack.enter_context(EmbeddedRobot.running(real_time_factor=real_time_factor))
        echo(f"robot bridge (zenoh router {robot.endpoint}) and simulated AMBER-3M up")
        worker.wait_ready()
        echo(f"worker ready after {time.monotonic() - t0:.1f} s")
        osess = stack.enter_context(
            open_session(ZenohSettings(mode="client", connect=[robot.endpoint]))
        )
        client = stack.enter_context(ExperimentClient(osess, experiment_id))
        operator = stack.enter_context(SimulatedOperator(
            client, utility, random_seed=random_seed, delay_s=operator_delay_s))
        settings = ExperimentSettings(
            experiment_id=experiment_id, redis_url=rds.url, broker_url=rds.url,
            connect=[robot.endpoint], robot_id=robot.robot_id, random_seed=random_seed,
            trial_steps=trial_steps, max_iterations=iterations, presolve_next=presolve_next,
        )
        echo(f"hidden utility optimum {np.round(utility.optimum, 3).tolist()}; "
             f"experiment {experiment_id}, {iterations} iterations")

        def on_event(event: str, record: ExperimentRecord) -> None:
            if event == "told":
                echo(_describe_iteration(record, utility))
            elif event == "awaiting":
                echo(f"iteration {record.iterations[-1].iteration}: awaiting the operator")

        record = run_service(settings=settings, on_event=on_event)
        if operator.failures:
            echo(f"operator errors: {operator.failures}")
        stored = ExperimentStore.from_url(rds.url).load(experiment_id)
        waits = _waits_after_answer(stored or record)
        if waits:
            echo(f"answer -> next prompt: median {float(np.median(waits)):.1f} s, max "
                 f"{max(waits):.1f} s over {len(waits)} answers"
                 f"{' (next batch pre-solved while judging)' if presolve_next else ''}")
        echo(f"done in {time.monotonic() - t0:.1f} s: {record.iterations_done} iterations, "
             f"a* history {[round(utility.normalized(a), 3) for a in record.a_star_history]}")
        return DemoResult(record=stored or record, utility=utility)
    raise AssertionError("unreachable")  # pragma: no cover
