"""The worker container's health check: its heartbeat key in a real redis-server."""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

import pytest

from services.local.harness import free_port
from services.local.healthcheck import main
from shared import keys


def test_worker_is_healthy_only_with_its_own_hosts_heartbeat(
    redis_factory: Callable[..., Any], monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    server = redis_factory(password="pw")
    monkeypatch.setenv("GAITPREF_BROKER_URL", server.url)
    monkeypatch.setenv("GAITPREF_REDIS_PASSWORD", "pw")
    client = server.client()
    client.set(keys.worker_heartbeat_key("gaitpref-1@another-host"), "1", px=10_000)
    assert main(["worker"]) == 1
    assert "no heartbeat" in capsys.readouterr().err
    node = f"gaitpref-7@{socket.gethostname()}"
    client.set(keys.worker_heartbeat_key(node), "1", px=10_000)
    assert main(["worker"]) == 0
    assert capsys.readouterr().out.strip() == node
    assert main(["bogus"]) == 2


def test_an_unreachable_broker_is_unhealthy(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("GAITPREF_BROKER_URL", f"redis://127.0.0.1:{free_port()}/0")
    monkeypatch.setenv("GAITPREF_CONNECT_TIMEOUT_S", "0")
    assert main(["worker"]) == 1
    assert "unreachable" in capsys.readouterr().err
