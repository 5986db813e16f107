"""A deployed-profile worker and client over ``rediss://`` (TLS) with a password."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr

from services.local.harness import RedisServer, make_tls_files
from services.optimizer_worker.client import make_client_app, submit_batch
from services.optimizer_worker.settings import WorkerSettings
from shared.errors import InputError
from shared.redis_client import RedisSettings
from shared.schemas.gait import SolverOptions

pytestmark = pytest.mark.integration

# Delivery tests (queues, caches, lost workers): the coarse 10-node mesh alone and no
# certificate, so that a solve stays far inside the time limits on a loaded machine. The
# certified solve path is tested in tests/unit/optimizer_worker/test_certify.py and end to end
# in tests/integration/test_experiment.py and tests/e2e.
OPTIONS = SolverOptions(n_nodes=10, fine_n_nodes=None, certify=False)
PASSWORD = "correct-horse-battery"
A_STAR = [0.44, 0.54, 0.076, -0.6, 0.32]


@pytest.fixture
def tls_redis(tmp_path: Path, redis_factory: Callable[..., RedisServer]) -> tuple[str, Path]:
    """A password-protected redis-server speaking only TLS; its URL and CA file."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    server = redis_factory(password=PASSWORD, tls=make_tls_files(tmp_path / "tls"))
    assert server.tls is not None
    return server.url, server.tls.ca_path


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
        profile="deployed",
        redis=RedisSettings(url=url, password=SecretStr(PASSWORD), tls_ca_certs_path=str(ca)),
        solver_options=OPTIONS,
    )
    out = submit_batch([A_STAR], app=make_client_app(settings)).results(timeout_s=90)
    assert out[0].error is None and out[0].result is not None
    assert out[0].result.action == A_STAR

    # The same deployment without the password is refused at start-up, with the fix.
    with pytest.raises(InputError, match="GAITPREF_REDIS_PASSWORD"):
        make_client_app(
            WorkerSettings(
                profile="deployed", redis=RedisSettings(url=url, tls_ca_certs_path=str(ca))
            )
        )
    no_password = {**env, "GAITPREF_REDIS_PASSWORD": ""}
    refused = worker_factory(url, solver_options=OPTIONS, env=no_password, wait=False)
    assert refused.proc is not None
    assert refused.proc.wait(timeout=60) != 0
    assert "refuses a Redis without a password" in refused.log()
