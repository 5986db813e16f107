"""The process harness: processes stopped by pid (whole groups, also on failure), free ports, and
real ``redis-server`` processes with persistence, a password and TLS."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import sys
import time
from pathlib import Path

import pytest
import redis

from services.local.harness import (
    ManagedProcess,
    RedisServer,
    client_session,
    endpoint_port,
    free_port,
    loopback_endpoint,
    make_tls_files,
    router_process,
    wait_port,
)
from shared.errors import ServiceUnavailableError

SLEEPER = [sys.executable, "-c", "import time; time.sleep(120)"]

needs_redis = pytest.mark.skipif(shutil.which("redis-server") is None,
                                 reason="redis-server is not installed (scripts/test.sh does it)")


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _wait_file(path: Path, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().strip():
            return path.read_text().strip()
        time.sleep(0.02)
    raise AssertionError(f"{path} was not written")


def test_free_port_is_bindable_and_endpoints_name_it() -> None:
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
    endpoint = loopback_endpoint()
    assert endpoint.startswith("tcp/127.0.0.1:") and 0 < endpoint_port(endpoint) < 65536


def test_wait_port_says_what_does_not_listen() -> None:
    with pytest.raises(ServiceUnavailableError, match=r"127\.0\.0\.1:\d+"):
        wait_port(free_port(), timeout_s=0.2)


def test_process_is_stopped_by_pid_also_when_the_body_fails(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="boom"), \
            ManagedProcess(SLEEPER, log_path=tmp_path / "p.log") as proc:
        pid = proc.pid
        assert proc.running and _alive(pid)
        raise RuntimeError("boom")
    assert not _alive(pid)
    assert not proc.running
    with pytest.raises(ServiceUnavailableError, match="start"):
        _ = proc.pid


def test_a_group_is_stopped_with_its_children(tmp_path: Path) -> None:
    child_pid = tmp_path / "child.pid"
    parent = (
        "import subprocess, sys, time; "
        f"c = subprocess.Popen({SLEEPER!r}); "
        f"open({str(child_pid)!r}, 'w').write(str(c.pid)); time.sleep(120)"
    )
    with ManagedProcess([sys.executable, "-c", parent], group=True) as proc:
        child = int(_wait_file(child_pid))
        assert os.getpgid(child) == proc.pid
    assert not _alive(child)


def test_a_process_that_ignores_sigterm_is_killed(tmp_path: Path) -> None:
    stubborn = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                f"open({str(tmp_path / 'ready')!r}, 'w').write('1'); time.sleep(120)")
    proc = ManagedProcess([sys.executable, "-c", stubborn], stop_timeout_s=0.5).start()
    pid = proc.pid
    _wait_file(tmp_path / "ready")
    proc.stop()
    assert not _alive(pid)


@needs_redis
def test_redis_persistent_across_restart_on_the_same_port(tmp_path: Path) -> None:
    with RedisServer(tmp_path / "aof", persistent=True) as server:
        port = server.port
        server.client().set("k", "v")
        server.restart()
        assert server.port == port and server.client().get("k") == b"v"
    with RedisServer(tmp_path / "plain") as server:
        server.client().set("k", "v")
        server.restart()
        assert server.client().get("k") is None


@needs_redis
def test_redis_with_a_password(tmp_path: Path) -> None:
    with RedisServer(tmp_path, password="s3cret") as server:
        assert server.client().ping()
        with pytest.raises(redis.exceptions.AuthenticationError):
            redis.Redis.from_url(server.url, socket_timeout=2).ping()


@needs_redis
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")
def test_redis_over_tls_only(tmp_path: Path) -> None:
    tls = make_tls_files(tmp_path / "tls")
    with RedisServer(tmp_path / "redis", tls=tls) as server:
        assert server.url.startswith("rediss://127.0.0.1:")
        assert server.client().ping()
        with pytest.raises(redis.exceptions.ConnectionError):
            redis.Redis(port=server.port, socket_timeout=1).ping()  # plain TCP is refused


def test_router_process_takes_client_sessions_and_stops_cleanly(tmp_path: Path) -> None:
    endpoint = loopback_endpoint()
    with router_process(endpoint, log_path=tmp_path / "router.log") as router:
        with client_session(endpoint, timeout_s=60.0) as session:
            assert str(session.zid())
        router.kill(signal.SIGTERM)
        assert router.wait(timeout_s=30) == 0, router.log()[-2000:]
