"""``gaitpref report`` as a process against a real ``redis-server`` with the deployment's ACL
(deploy/redis/users.acl): the experiment and its recorded telemetry written as the ``learner``
user (the experiment service, whose recorder appends the telemetry), the report read as the
read-only ``operator`` user; and the error an unknown experiment gets.
"""

from __future__ import annotations

import base64
import gzip
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import redis

from services.learner.experiment_store import ExperimentStore
from services.learner.report import FIGURE_FILES
from services.local.harness import CLI_MODULE, REPO_ROOT, RedisServer
from shared.schemas.experiment import ExperimentRecord

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

DATA = REPO_ROOT / "tests" / "data" / "report_experiment.json.gz"
STORE_DB = 2  # the deployment's experiment records


@pytest.fixture
def acl_redis(tmp_path: Path, deployed_acl: Any) -> Any:
    with RedisServer(tmp_path / "redis", acl_path=deployed_acl(),
                     acl_user=("healthcheck", "pw-healthcheck-x")) as server:
        yield server


def _gaitpref(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", CLI_MODULE, *args], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=180)


def test_the_report_command_draws_a_stored_experiment_as_the_operator(
    acl_redis: RedisServer, tmp_path: Path
) -> None:
    doc = json.loads(gzip.decompress(DATA.read_bytes()))
    record = ExperimentRecord.model_validate(doc["record"]).model_copy(update={"revision": 0})
    learner = ExperimentStore(redis.Redis(port=acl_redis.port, db=STORE_DB, username="learner",
                                          password="pw-learner-x", socket_timeout=5))
    learner.save(record)
    learner.append_telemetry(record.experiment_id, {
        tid: [base64.b64decode(c) for c in chunks] for tid, chunks in doc["telemetry"].items()})
    out = tmp_path / "report"
    url = f"redis://operator:pw-operator-x@127.0.0.1:{acl_redis.port}/{STORE_DB}"
    done = _gaitpref("report", "--experiment", record.experiment_id, "--out", str(out),
                     "--redis", url)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted([*FIGURE_FILES, "index.html"])
    assert f"telemetry of {len(doc['telemetry'])} trials" in done.stdout
    assert str(out / "index.html") in done.stdout
    # an unknown experiment: exit 2, one line naming the option and the fix
    missing = _gaitpref("report", "--experiment", "nope", "--out", str(tmp_path / "x"),
                        "--redis", url)
    assert missing.returncode == 2, missing.stderr
    assert "--experiment" in missing.stderr and "gaitpref experiment run" in missing.stderr
    assert not (tmp_path / "x").exists()
