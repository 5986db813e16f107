"""Settings of the bridge and the simulated robot (services/robot_bridge/settings.py)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
from shared.transport import zenoh_config
from shared.zenoh_settings import ZenohSettings


def test_env_prefix_and_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_BRIDGE_ROBOT_ID", "amber-7")
    monkeypatch.setenv("GAITPREF_BRIDGE_ZENOH__LISTEN", '["tcp/127.0.0.1:17447"]')
    monkeypatch.setenv("GAITPREF_BRIDGE_WATCHDOG_TIMEOUT_S", "0.25")
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_REAL_TIME_FACTOR", "0")
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_SIM__SPRING_FEET", "true")
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_ZENOH__CONNECT", '["tcp/127.0.0.1:17447"]')
    b = BridgeSettings()
    assert (b.robot_id, b.watchdog_timeout_s) == ("amber-7", 0.25)
    # the keys the environment does not set keep the bridge's defaults (a router)
    assert b.zenoh == ZenohSettings(mode="router", listen=["tcp/127.0.0.1:17447"])
    r = SimRobotSettings()
    assert r.real_time_factor == 0 and r.sim.spring_feet is True
    assert r.zenoh == ZenohSettings(mode="client", connect=["tcp/127.0.0.1:17447"])


def test_defaults_are_a_router_and_its_client() -> None:
    assert BridgeSettings().zenoh == ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7447"])
    assert SimRobotSettings().zenoh == ZenohSettings.client()
    assert SimRobotSettings().zenoh.connect == ["tcp/127.0.0.1:7447"]


def test_keyword_overrides_merge_onto_the_service_defaults() -> None:
    b = BridgeSettings(zenoh={"connect": ["tcp/127.0.0.1:7450"]})
    assert (b.zenoh.mode, b.zenoh.listen, b.zenoh.connect) == (
        "router", ["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7450"])
    given = ZenohSettings(mode="peer", listen=["tcp/127.0.0.1:7451"])
    assert SimRobotSettings(zenoh=given).zenoh == given


def test_no_endpoint_and_no_scouting_is_refused_at_construction(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with pytest.raises(ValidationError, match="never meet"):
        BridgeSettings(zenoh={"listen": [], "connect": []})
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_ZENOH__CONNECT", "[]")
    with pytest.raises(ValidationError, match="never meet"):
        SimRobotSettings()
    assert ZenohSettings(multicast_scouting=True).multicast_scouting


def test_unknown_zenoh_key_is_refused() -> None:
    with pytest.raises(ValidationError, match="endpoints"):
        BridgeSettings(zenoh={"endpoints": ["tcp/127.0.0.1:7447"]})


def test_bad_robot_id_is_refused() -> None:
    with pytest.raises(ValidationError):
        BridgeSettings(robot_id="a/b")


def test_zenoh_config_has_explicit_endpoints_and_no_multicast() -> None:
    cfg = zenoh_config(ZenohSettings(listen=["tcp/127.0.0.1:17448"], connect=[]))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17448"]
    assert json.loads(cfg.get_json("mode")) == "peer"
