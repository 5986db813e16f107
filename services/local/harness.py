"""The one process harness: free loopback ports, ``redis-server``, Celery optimizer workers, zenoh
bridge and simulated-robot processes, and the bridge + robot embedded in this process.

Used by the test fixtures, the embedded demo (:mod:`services.local.demo`) and the benchmarks.
Every process started here runs on 127.0.0.1, is stopped by its pid (SIGTERM, then SIGKILL if it
lingers; a whole process group where it has a pool), and is a context manager, so it is stopped
also when the code using it fails::

    with RedisServer(tmp / "redis") as redis_server, \\
            WorkerProcess(redis_server.url, log_path=tmp / "worker.log") as worker:
        worker.wait_ready()
        ...
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

from shared import keys
from shared.errors import ServiceUnavailableError
from shared.schemas.gait import SolverOptions

if TYPE_CHECKING:
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore
    from shared.redis_client import RedisSettings
    from shared.schemas.experiment import ExperimentRecord

REPO_ROOT = Path(__file__).resolve().parents[2]
#: ``python -m <this>`` is the ``gaitpref`` command line.
CLI_MODULE = "services.local.cli"
#: ``python -m <this> worker ...`` runs one Celery optimizer worker (main process + pool).
WORKER_MODULE = "services.optimizer_worker.worker_commands"
#: Environment of every numerical child process: one BLAS/OpenMP thread each.
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}
_names = itertools.count()


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_endpoint() -> str:
    """A zenoh TCP endpoint on a free 127.0.0.1 port, e.g. ``tcp/127.0.0.1:40123``."""
    return f"tcp/127.0.0.1:{free_port()}"


def endpoint_port(endpoint: str) -> int:
    """The port of a zenoh endpoint ``tcp/127.0.0.1:<port>``."""
    return int(endpoint.rsplit(":", 1)[1])


def wait_port(port: int, *, host: str = "127.0.0.1", timeout_s: float = 60.0) -> None:
    """Block until something accepts TCP connections on ``host:port``.

    Raises:
        ServiceUnavailableError: nothing listens after ``timeout_s`` seconds.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise ServiceUnavailableError(f"nothing listens on {host}:{port} after {timeout_s:g} s")


class ManagedProcess:
    """One child process, started from ``argv`` and stopped by its pid.

    Args:
        argv: the command line.
        log_path: file receiving stdout and stderr (appended); None = discarded.
        env: variables added to this process's environment (after :data:`SINGLE_THREAD_ENV`).
        group: run in its own session (process group) and signal the whole group, for
            processes with children (a Celery pool).
        stop_timeout_s: how long :meth:`stop` waits after SIGTERM before SIGKILL [s].
        cwd: working directory (default: the repository root).
    """

    def __init__(self, argv: Sequence[str], *, log_path: Path | None = None,
                 env: Mapping[str, str] | None = None, group: bool = False,
                 stop_timeout_s: float = 15.0, cwd: Path = REPO_ROOT) -> None:
        self.argv = list(argv)
        self.log_path = log_path
        self.env = {**os.environ, **SINGLE_THREAD_ENV, **(env or {})}
        self.group = group
        self.stop_timeout_s = stop_timeout_s
        self.cwd = cwd
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        """The pid of the running process.

        Raises:
            ServiceUnavailableError: it was never started or is already stopped.
        """
        if self.proc is None:
            raise ServiceUnavailableError(f"{self.argv[0]} is not running: call start() first")
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> Self:
        if self.log_path is None:
            self.proc = subprocess.Popen(self.argv, cwd=self.cwd, env=self.env,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                         start_new_session=self.group)
        else:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            with self.log_path.open("ab") as log:
                self.proc = subprocess.Popen(self.argv, cwd=self.cwd, env=self.env, stdout=log,
                                             stderr=subprocess.STDOUT,
                                             start_new_session=self.group)
        return self

    def log(self) -> str:
        """What the process wrote so far ("" without a log file)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")

    def wait(self, *, timeout_s: float) -> int:
        """Wait for the process to exit; its exit status."""
        if self.proc is None:
            raise ServiceUnavailableError(f"{self.argv[0]} is not running: call start() first")
        return self.proc.wait(timeout=timeout_s)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the process (or its whole group); reap it after SIGKILL."""
        if self.proc is None or self.proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            if self.group:
                os.killpg(self.proc.pid, sig)
            else:
                os.kill(self.proc.pid, sig)
        if sig == signal.SIGKILL:
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        """SIGTERM by pid (a clean shutdown), SIGKILL if it lingers; idempotent."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.kill(signal.SIGTERM)
            try:
                self.proc.wait(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
        if self.group:  # pool processes may outlive their main process briefly
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc = None

    def __enter__(self) -> Self:
        return self.start() if self.proc is None else self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


# ---- redis-server -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TlsFiles:
    """A CA and a server certificate for 127.0.0.1 signed by it (PEM files)."""

    ca_path: Path
    cert_path: Path
    key_path: Path


def make_tls_files(workdir: Path) -> TlsFiles:
    """Create a throw-away CA and a server certificate for ``IP:127.0.0.1`` with ``openssl``.

    Raises:
        ServiceUnavailableError: ``openssl`` is not installed.
    """
    if shutil.which("openssl") is None:
        raise ServiceUnavailableError("openssl not found. Fix: apt-get install openssl")
    workdir.mkdir(parents=True, exist_ok=True)

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=workdir, check=True, capture_output=True)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=ca",
            "-keyout", "ca.key", "-out", "ca.pem")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1",
            "-keyout", "server.key", "-out", "server.csr")
    (workdir / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-days", "1", "-extfile", "san.ext", "-out", "server.pem")
    return TlsFiles(ca_path=workdir / "ca.pem", cert_path=workdir / "server.pem",
                    key_path=workdir / "server.key")


def redis_binary() -> str:
    """Path of ``redis-server``.

    Raises:
        ServiceUnavailableError: it is not installed.
    """
    binary = shutil.which("redis-server")
    if binary is None:
        raise ServiceUnavailableError(
            "redis-server not found. Fix: apt-get install redis-server (scripts/test.sh and "
            "scripts/bootstrap.sh do it)"
        )
    return binary


#: ``maxmemory`` of a persistent test server, as deploy/redis/redis.conf.
PERSISTENT_MAXMEMORY = "256mb"


class RedisServer(ManagedProcess):
    """A ``redis-server`` on 127.0.0.1 in its own directory (restartable on the same port).

    Args:
        workdir: its directory (dump/AOF files, ``redis.log``).
        port: TCP port; None = a free one.
        persistent: keep data across :meth:`restart` (its append-only file) instead of none:
            a non-persistent server's :meth:`restart` first removes the AOF (a fresh server).
        aof: the append-only file with ``appendfsync everysec`` (as ``deploy/redis/redis.conf``),
            which the experiment service requires of its store; False = no persistence at all
            (a store it refuses, for tests of that refusal).
        password: ``requirepass``; None = no password.
        tls: serve only TLS on ``port`` with these files (clients need not present a
            certificate); None = plain TCP.
        acl_path: an aclfile (Redis ACL users, e.g. rendered from ``deploy/redis/users.acl``);
            None = the default user only. :meth:`start` then pings as ``acl_user``.
        acl_user: ``(user, password)`` that :meth:`start` and :meth:`client` authenticate as.

    A persistent server has the deployment's memory limit and policy
    (:data:`PERSISTENT_MAXMEMORY`, ``noeviction``: writes fail past it, no record is evicted).
    """

    def __init__(self, workdir: Path, *, port: int | None = None, persistent: bool = False,
                 password: str | None = None, tls: TlsFiles | None = None,
                 acl_path: Path | None = None,
                 acl_user: tuple[str, str] | None = None, aof: bool = True) -> None:
        if persistent and not aof:
            raise ValueError("RedisServer: persistent=True needs aof=True (its data is the AOF)")
        self.workdir = workdir
        self.port = port or free_port()
        self.persistent = persistent
        self.aof = aof
        self.password = password
        self.tls = tls
        self.acl_user = acl_user
        argv = [redis_binary(), "--bind", "127.0.0.1", "--protected-mode", "yes",
                "--dir", str(workdir), "--save", "",
                "--appendonly", "yes" if aof else "no", "--appendfsync", "everysec",
                "--logfile", str(workdir / "redis.log")]
        if tls is None:
            argv += ["--port", str(self.port)]
        else:
            argv += ["--port", "0", "--tls-port", str(self.port),
                     "--tls-cert-file", str(tls.cert_path), "--tls-key-file", str(tls.key_path),
                     "--tls-ca-cert-file", str(tls.ca_path), "--tls-auth-clients", "no"]
        if password is not None:
            argv += ["--requirepass", password]
        if persistent:
            argv += ["--maxmemory", PERSISTENT_MAXMEMORY, "--maxmemory-policy", "noeviction"]
        if acl_path is not None:
            argv += ["--aclfile", str(acl_path)]
        super().__init__(argv, cwd=workdir)

    @property
    def url(self) -> str:
        """``redis://`` (or ``rediss://`` with TLS) URL of database 0, without the password."""
        scheme = "redis" if self.tls is None else "rediss"
        return f"{scheme}://127.0.0.1:{self.port}/0"

    def settings(self) -> RedisSettings:
        """The :class:`shared.redis_client.RedisSettings` of this server (URL, password, CA)."""
        from pydantic import SecretStr

        from shared.redis_client import RedisSettings

        return RedisSettings(
            url=self.url, password=None if self.password is None else SecretStr(self.password),
            tls_ca_certs_path=None if self.tls is None else str(self.tls.ca_path),
        )

    def client(self, *, socket_timeout_s: float = 2.0,
               socket_connect_timeout_s: float = 2.0) -> Any:
        """A :func:`shared.redis_client.redis_client` of this server (password, or
        :attr:`acl_user`, and CA filled in) that does not retry: a stopped server fails the
        call at once."""
        from pydantic import SecretStr

        from shared.redis_client import redis_client

        update: dict[str, Any] = {"socket_timeout_s": socket_timeout_s,
                                  "socket_connect_timeout_s": socket_connect_timeout_s,
                                  "retry_budget_s": 0.0}
        if self.acl_user is not None:
            update["username"], update["password"] = self.acl_user[0], SecretStr(self.acl_user[1])
        return redis_client(self.settings().model_copy(update=update))

    def start(self, *, timeout_s: float = 10.0) -> Self:
        """Start and wait until it answers PING.

        Raises:
            ServiceUnavailableError: it exited or did not answer in ``timeout_s`` seconds.
        """
        import redis

        self.workdir.mkdir(parents=True, exist_ok=True)
        super().start()
        assert self.proc is not None
        client = self.client(socket_timeout_s=0.2, socket_connect_timeout_s=0.2)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline and self.proc.poll() is None:
                try:
                    if client.ping():
                        return self
                except redis.exceptions.RedisError:
                    time.sleep(0.02)
        finally:
            client.close()
        self.stop()
        raise ServiceUnavailableError(
            f"redis-server did not start on port {self.port}: see {self.workdir / 'redis.log'}"
        )

    def restart(self, *, down_s: float = 0.0) -> None:
        """Stop and start again on the same port (after ``down_s`` seconds of outage); a
        non-persistent server comes back empty (its AOF removed)."""
        self.stop()
        if not self.persistent:
            shutil.rmtree(self.workdir / "appendonlydir", ignore_errors=True)  # Redis >= 7
            (self.workdir / "appendonly.aof").unlink(missing_ok=True)  # Redis < 7
        time.sleep(down_s)
        self.start()


# ---- Celery optimizer worker ------------------------------------------------------------------


class WorkerProcess(ManagedProcess):
    """One Celery optimizer worker (``python -m services.optimizer_worker.worker_commands
    worker``: a main process and its pool, in their own process group), logging at INFO to
    ``log_path``.

    Args:
        broker_url: the Redis broker.
        log_path: its log (read by :meth:`wait_ready`, :meth:`received`).
        name: Celery node name (before ``@localhost``); None = a unique one.
        concurrency: pool processes.
        solver_options: passed as ``GAITPREF_SOLVER_OPTIONS``; None = the worker's default.
        env: extra environment (``GAITPREF_...`` settings).
    """

    def __init__(self, broker_url: str, *, log_path: Path, name: str | None = None,
                 concurrency: int = 1, solver_options: SolverOptions | None = None,
                 env: Mapping[str, str] | None = None) -> None:
        self.broker_url = broker_url
        self.name = name or f"worker-{os.getpid()}-{next(_names)}"
        self.concurrency = concurrency
        worker_env = {"GAITPREF_WORKER_LOG_LEVEL": "INFO"}
        if solver_options is not None:
            worker_env["GAITPREF_SOLVER_OPTIONS"] = solver_options.model_dump_json()
        super().__init__(
            [sys.executable, "-m", WORKER_MODULE, "worker", "--concurrency", str(concurrency),
             "--broker", broker_url, "--hostname", f"{self.name}@localhost"],
            log_path=log_path, env={**worker_env, **(env or {})}, group=True,
        )

    def wait_ready(self, *, timeout_s: float = 180.0) -> Self:
        """Wait until the worker consumes and every pool process is up with its NLP (built in
        the worker's main process and inherited, ``solver process <pid> up``).

        Raises:
            ServiceUnavailableError: it exited, or was not ready in ``timeout_s`` seconds.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self.log()
            if self.proc is not None and self.proc.poll() is not None:
                raise ServiceUnavailableError(f"worker {self.name} exited early:\n{text[-3000:]}")
            if " ready." in text and text.count("solver process ") >= self.concurrency:
                return self
            time.sleep(0.1)
        raise ServiceUnavailableError(
            f"worker {self.name} was not ready in {timeout_s:g} s:\n{self.log()[-3000:]}"
        )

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

    def cpu_s(self) -> float:
        """CPU time [s] (user + system) of the live processes of its group (Linux ``/proc``)."""
        tick = os.sysconf("SC_CLK_TCK")
        total = 0
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == self.pid:  # fields[2] = pgrp (after state, ppid)
                total += int(fields[11]) + int(fields[12])  # utime, stime
        return total / tick


# ---- zenoh: gaitpref commands as processes, the robot embedded --------------------------------


def gaitpref_process(args: Sequence[str], *, log_path: Path | None = None,
                     env: Mapping[str, str] | None = None,
                     stop_timeout_s: float = 30.0) -> ManagedProcess:
    """``gaitpref <args>`` as a child process (not started yet)."""
    return ManagedProcess([sys.executable, "-m", CLI_MODULE, *args], log_path=log_path,
                          env=env, stop_timeout_s=stop_timeout_s)


def bridge_process(endpoint: str, robot_id: str, *, log_path: Path | None = None
                   ) -> ManagedProcess:
    """``gaitpref bridge``: the robot bridge, a zenoh router listening on ``endpoint``."""
    return gaitpref_process(["bridge", "--robot-id", robot_id, "--listen", endpoint],
                            log_path=log_path)


def router_process(endpoint: str, *, log_path: Path | None = None) -> ManagedProcess:
    """``gaitpref router``: a bare zenoh router listening on ``endpoint``."""
    return gaitpref_process(["router", "--listen", endpoint], log_path=log_path)


def sim_robot_process(endpoint: str, robot_id: str, *, real_time_factor: float = 0.0,
                      log_path: Path | None = None) -> ManagedProcess:
    """``gaitpref sim-robot``: the simulated AMBER-3M, a zenoh client of ``endpoint``
    (``real_time_factor`` 0 = as fast as the CPU allows)."""
    return gaitpref_process(["sim-robot", "--robot-id", robot_id, "--connect", endpoint,
                             "--real-time-factor", f"{real_time_factor:g}"], log_path=log_path)


@contextmanager
def robot_processes(robot_id: str, *, real_time_factor: float = 0.0,
                    logdir: Path | None = None) -> Iterator[str]:
    """The bridge and the simulated robot, each its own process; yields the router endpoint.

    The robot starts once the router listens; on exit the robot (a client) stops before its
    router.
    """
    endpoint = loopback_endpoint()
    with ExitStack() as stack:
        stack.enter_context(bridge_process(
            endpoint, robot_id, log_path=None if logdir is None else logdir / "bridge.log"))
        wait_port(endpoint_port(endpoint))
        stack.enter_context(sim_robot_process(
            endpoint, robot_id, real_time_factor=real_time_factor,
            log_path=None if logdir is None else logdir / "robot.log"))
        yield endpoint


def client_session(endpoint: str, *, timeout_s: float = 60.0) -> Any:
    """A zenoh client session of the router at ``endpoint``, retried while the router starts.

    Raises:
        ServiceUnavailableError: no router answered in ``timeout_s`` seconds.
    """
    from shared.transport import open_session
    from shared.zenoh_settings import ZenohSettings

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(ZenohSettings.client([endpoint]))
        except ServiceUnavailableError as exc:  # open_session's form of zenoh's ZError
            if time.monotonic() > deadline:
                raise ServiceUnavailableError(
                    f"no zenoh router at {endpoint} after {timeout_s:g} s: {exc}") from exc
            time.sleep(0.5)


def wait_alive(session: Any, robot_id: str, *, timeout_s: float = 60.0) -> None:
    """Block until the liveliness tokens of the bridge and of the robot ``robot_id`` show.

    Raises:
        ServiceUnavailableError: they did not within ``timeout_s`` seconds.
    """
    want = {keys.robot_key(robot_id, keys.ALIVE_BRIDGE_LEAF),
            keys.robot_key(robot_id, keys.ALIVE_ROBOT_LEAF)}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = session.liveliness().get(f"{keys.ROBOTS_PREFIX}/{robot_id}/alive/**",
                                           timeout=1.0)
        found = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        if want <= found:
            return
        time.sleep(0.2)
    raise ServiceUnavailableError(f"bridge/robot {robot_id} not alive after {timeout_s:g} s")


@dataclass
class EmbeddedRobot:
    """The robot bridge (a zenoh router on a free loopback port) and the simulated robot (its
    client), each on its own session in this process."""

    endpoint: str
    robot_id: str

    @classmethod
    @contextmanager
    def running(cls, *, robot_id: str = "amber3m-sim", real_time_factor: float = 0.0
                ) -> Iterator[EmbeddedRobot]:
        from services.robot_bridge.bridge import Bridge
        from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
        from services.robot_bridge.sim_robot import SimRobot
        from shared.transport import open_session
        from shared.zenoh_settings import ZenohSettings

        endpoint = loopback_endpoint()
        bs = BridgeSettings(robot_id=robot_id,
                            zenoh=ZenohSettings(mode="router", listen=[endpoint]))
        rs = SimRobotSettings(robot_id=robot_id, zenoh=ZenohSettings.client([endpoint]),
                              real_time_factor=real_time_factor)
        with ExitStack() as stack:
            bsess = stack.enter_context(open_session(bs.zenoh))
            stack.enter_context(Bridge(bsess, bs))
            rsess = stack.enter_context(open_session(rs.zenoh))
            stack.enter_context(SimRobot(rsess, rs))
            yield cls(endpoint=endpoint, robot_id=robot_id)


class TelemetryProbe:
    """An independent listener of one robot's 1 kHz telemetry on ``session``: every batch goes
    into :attr:`log` (a :class:`services.robot_bridge.summary.TelemetryLog`, which counts frames
    and sequence gaps) and its arrival time [s, ``time.monotonic``] into :attr:`arrivals`.

    Subscribed from ``__enter__`` (then ``settle_s`` for the subscription to propagate) until
    ``__exit__``.
    """

    def __init__(self, session: Any, robot_id: str, *, trial_id: str, settle_s: float = 0.2
                 ) -> None:
        from services.robot_bridge.summary import TelemetryLog

        self.session = session
        self.key = keys.robot_key(robot_id, keys.ROBOT_TELEMETRY_LEAF)
        self.settle_s = settle_s
        self.log = TelemetryLog(trial_id=trial_id)
        self.arrivals: list[float] = []
        self._lock = threading.Lock()
        self._sub: Any = None

    def _on_batch(self, sample: Any) -> None:
        from shared.schemas.bridge import decode_telemetry

        batch = decode_telemetry(sample.payload.to_bytes())
        with self._lock:
            self.log.add(batch)
            self.arrivals.append(time.monotonic())

    @property
    def wall_span_s(self) -> float:
        """Wall time from the first to the last batch [s] (nan with fewer than two)."""
        with self._lock:
            return (self.arrivals[-1] - self.arrivals[0] if len(self.arrivals) > 1
                    else float("nan"))

    def __enter__(self) -> Self:
        self._sub = self.session.declare_subscriber(self.key, self._on_batch)
        time.sleep(self.settle_s)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class ExperimentServiceThread:
    """The experiment service of ``settings`` (``services.learner.experiment_node.run``) in a
    thread of this process, stopped on exit; an error it raised fails the exit."""

    def __init__(self, settings: ExperimentSettings) -> None:
        self.stop = threading.Event()
        self.result: dict[str, Any] = {}
        self.thread = threading.Thread(target=self._run, args=(settings,), daemon=True)

    def _run(self, settings: ExperimentSettings) -> None:
        from services.learner.experiment_node import run

        try:
            self.result["record"] = run(settings=settings, stop=self.stop)
        except Exception as exc:  # reported by __exit__
            self.result["error"] = exc

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=60)
        assert not self.thread.is_alive(), "the experiment service did not stop"
        assert "error" not in self.result, self.result.get("error")


def wait_record(store: ExperimentStore, experiment_id: str,
                predicate: Callable[[ExperimentRecord], bool], timeout_s: float = 120.0, *,
                period_s: float = 0.05) -> ExperimentRecord:
    """The stored record of ``experiment_id`` once ``predicate`` holds for it, polled every
    ``period_s``.

    Raises:
        TimeoutError: not within ``timeout_s`` (with the record as it last was).
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rec = store.load(experiment_id)
        if rec is not None and predicate(rec):
            return rec
        time.sleep(period_s)
    raise TimeoutError(f"experiment {experiment_id}: condition not met in {timeout_s} s: "
                       f"{store.load(experiment_id)}")
