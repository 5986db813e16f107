"""Settings of the bridge and the simulated robot (services/robot_bridge/settings.py)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from services.robot_bridge.settings import BridgeSettings, SimRobotSettings, ZenohSettings
from services.robot_bridge.transport import zenoh_config


def test_env_prefix_and_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_BRIDGE_ROBOT_ID", "amber-7")
    monkeypatch.setenv("GAITPREF_BRIDGE_LISTEN", '["tcp/127.0.0.1:17447"]')
    monkeypatch.setenv("GAITPREF_BRIDGE_WATCHDOG_TIMEOUT_S", "0.25")
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_REAL_TIME_FACTOR", "0")
    monkeypatch.setenv("GAITPREF_BRIDGE_SIM_SIM__SPRING_FEET", "true")
    b = BridgeSettings()
    assert (b.robot_id, b.watchdog_timeout_s) == ("amber-7", 0.25)
    assert b.listen == ["tcp/127.0.0.1:17447"]
    assert b.multicast_scouting is False
    r = SimRobotSettings()
    assert r.real_time_factor == 0 and r.sim.spring_feet is True


def test_no_endpoint_and_no_scouting_is_refused() -> None:
    with pytest.raises(ValidationError, match="never meet"):
        BridgeSettings(listen=[], connect=[]).zenoh  # noqa: B018
    assert ZenohSettings(multicast_scouting=True).multicast_scouting


def test_bad_robot_id_is_refused() -> None:
    with pytest.raises(ValidationError):
        BridgeSettings(robot_id="a/b")


def test_zenoh_config_has_explicit_endpoints_and_no_multicast() -> None:
    cfg = zenoh_config(ZenohSettings(listen=["tcp/127.0.0.1:17448"], connect=[]))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:17448"]
    assert json.loads(cfg.get_json("mode")) == "peer"
