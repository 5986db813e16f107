"""A deployed-profile worker and client over ``rediss://`` (TLS) with a password."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from pydantic import SecretStr

from services.optimizer_worker.celery_app import make_app
from services.optimizer_worker.client import submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.errors import InputError
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

OPTIONS = SolverOptions(n_nodes=10)
PASSWORD = "correct-horse-battery"
A_STAR = [0.44, 0.54, 0.076, -0.6, 0.32]


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture
def tls_redis(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A password-protected redis-server speaking only TLS; yields its URL and CA file."""
    if shutil.which("redis-server") is None or shutil.which("openssl") is None:
        pytest.skip("redis-server and openssl are needed (scripts/test.sh installs redis-server)")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=ca",
             "-keyout", "ca.key", "-out", "ca.pem", cwd=tmp_path)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=127.0.0.1",
             "-keyout", "server.key", "-out", "server.csr", cwd=tmp_path)
    (tmp_path / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-days", "1", "-extfile", "san.ext", "-out", "server.pem",
             cwd=tmp_path)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    proc = subprocess.Popen(
        ["redis-server", "--port", "0", "--tls-port", str(port), "--bind", "127.0.0.1",
         "--tls-cert-file", "server.pem", "--tls-key-file", "server.key",
         "--tls-ca-cert-file", "ca.pem", "--tls-auth-clients", "no",
         "--requirepass", PASSWORD, "--save", "", "--appendonly", "no", "--dir", str(tmp_path)],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    url = f"rediss://127.0.0.1:{port}/0"
    try:
        client = redis.Redis.from_url(
            url, password=PASSWORD, ssl_ca_certs=str(tmp_path / "ca.pem"), socket_timeout=1
        )
        for _ in range(200):
            try:
                client.ping()
                break
            except redis.exceptions.ConnectionError:
                time.sleep(0.02)
        yield url, tmp_path / "ca.pem"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)


def test_deployed_worker_and_client_over_tls_with_password(
    tls_redis: tuple[str, Path], worker_factory: Callable[..., Any]
) -> None:
    url, ca = tls_redis
    env = {
        "GAITPREF_PROFILE": "deployed",
        "GAITPREF_REDIS_PASSWORD": PASSWORD,
        "GAITPREF_TLS_CA_CERTS_PATH": str(ca),
    }
    worker_factory(url, solver_options=OPTIONS, env=env)
    settings = WorkerSettings(
        profile="deployed", broker_url=url, redis_password=SecretStr(PASSWORD),
        tls_ca_certs_path=str(ca), solver_options=OPTIONS,
    )
    out = submit_batch([A_STAR], app=make_app(settings)).results(timeout_s=90)
    assert out[0].error is None and out[0].result is not None
    assert out[0].result.action == A_STAR

    # The same deployment without the password is refused at start-up, with the fix.
    with pytest.raises(InputError, match="GAITPREF_REDIS_PASSWORD"):
        make_app(WorkerSettings(profile="deployed", broker_url=url, tls_ca_certs_path=str(ca)))
    no_password = {**env, "GAITPREF_REDIS_PASSWORD": ""}
    refused = worker_factory(url, solver_options=OPTIONS, env=no_password, wait=False)
    assert refused.proc is not None
    assert refused.proc.wait(timeout=60) != 0
    assert "refuses a Redis without a password" in refused.log()
