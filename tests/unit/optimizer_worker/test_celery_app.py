"""The workers' Celery app: restricted remote control (the real worker's behaviour is in
tests/integration/test_redis_roles.py)."""

from __future__ import annotations

from celery.worker import control

from services.optimizer_worker.celery_app import REMOTE_CONTROL_COMMANDS, restrict_remote_control


def test_only_revoke_is_left_of_celerys_remote_control() -> None:
    table = dict(control.Panel.data)  # a copy: this process is no worker
    assert {"shutdown", "revoke", "pool_shrink", "cancel_consumer"} <= table.keys()
    removed = restrict_remote_control(table)
    assert set(table) == REMOTE_CONTROL_COMMANDS == {"revoke"}
    assert "shutdown" in removed and "cancel_consumer" in removed and "revoke" not in removed
    assert "shutdown" in control.Panel.data  # the registry itself untouched here
