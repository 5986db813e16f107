"""``gaitpref router``: a real zenoh router on loopback, its check and its configuration."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.local.harness import loopback_endpoint
from services.local.router import RouterSettings, check, router_config, run
from shared import keys
from shared.errors import InputError, ServiceUnavailableError
from shared.transport import open_session
from shared.zenoh_settings import ZenohSettings

pytestmark = pytest.mark.integration


@pytest.fixture
def router_endpoint(tmp_path: Path) -> Iterator[str]:
    endpoint = loopback_endpoint()
    config = tmp_path / "router.json5"
    config.write_text('// what the settings do not model goes here\n{ id: "aaaa1111" }\n')
    settings = RouterSettings(
        zenoh=ZenohSettings(mode="router", listen=[endpoint]), config_path=config
    )
    stop = threading.Event()
    thread = threading.Thread(target=run, kwargs={"settings": settings, "stop": stop})
    thread.start()
    try:
        check(connect=[endpoint], timeout_s=10.0)  # up once a client session opens
        yield endpoint
    finally:
        stop.set()
        thread.join(10.0)
    assert not thread.is_alive()


def test_check_opens_a_session_against_the_router_of_the_config_file(router_endpoint: str) -> None:
    found = check(connect=[router_endpoint])
    assert found.startswith("router aaaa1111 ")  # the id set in the JSON5 file


def test_check_alive_needs_the_liveliness_token(router_endpoint: str) -> None:
    with pytest.raises(ServiceUnavailableError, match="alive/bridge"):
        check(connect=[router_endpoint], alive="bridge", robot_id="r1", timeout_s=1.0)
    with open_session(ZenohSettings.client([router_endpoint])) as session:
        token = session.liveliness().declare_token(keys.robot_key("r1", keys.ALIVE_BRIDGE_LEAF))
        assert "alive/bridge alive" in check(
            connect=[router_endpoint], alive="bridge", robot_id="r1"
        )
        with pytest.raises(ServiceUnavailableError, match="alive/robot"):
            check(connect=[router_endpoint], alive="robot", robot_id="r1", timeout_s=1.0)
        token.undeclare()


def test_check_without_a_router_fails_within_its_timeout() -> None:
    with pytest.raises(ServiceUnavailableError, match="no zenoh router"):
        check(connect=[loopback_endpoint()], timeout_s=0.5)


def test_router_config_refuses_what_cannot_route(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"zenoh\.mode"):
        router_config(RouterSettings(zenoh=ZenohSettings(mode="peer", listen=["tcp/a:1"])))
    with pytest.raises(InputError, match=r"zenoh\.listen"):
        router_config(RouterSettings(zenoh=ZenohSettings(mode="router", connect=["tcp/a:1"])))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ not json5 ")
    with pytest.raises(InputError, match="config_path"):
        router_config(RouterSettings(config_path=bad))


def test_router_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_ROUTER_ZENOH__LISTEN", '["tcp/0.0.0.0:7447"]')
    settings = RouterSettings()
    assert settings.zenoh.mode == "router"
    assert settings.zenoh.listen == ["tcp/0.0.0.0:7447"]
    assert settings.zenoh.multicast_scouting is False
