"""The optimizer's client API stays light: importing it builds no worker and loads no solver."""

from __future__ import annotations

import subprocess
import sys

#: Modules a client of the workers must never load (the NLP, the task module, worker signals).
WORKER_ONLY = (
    "services.optimizer_worker.tasks",
    "services.optimizer_worker.celery_app",
    "services.optimizer_worker.solver",
    "services.optimizer_worker.collocation",
    "services.optimizer_worker.dynamics",
    "casadi",
)


def _loaded_after(module: str) -> list[str]:
    code = (
        f"import sys, {module}; "
        f"print(' '.join(m for m in {WORKER_ONLY!r} if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    return out.stdout.split()


def test_the_client_api_loads_no_worker_module() -> None:
    assert _loaded_after("services.optimizer_worker.client") == []


def test_the_learner_adapter_loads_no_worker_module() -> None:
    assert _loaded_after("services.learner.experiment_adapters") == []


def test_the_check_itself_sees_a_worker_module() -> None:
    loaded = _loaded_after("services.optimizer_worker.celery_app")
    assert "services.optimizer_worker.tasks" in loaded
