"""The one zenoh settings type (shared/zenoh_settings.py), embedded in each service's settings."""

from __future__ import annotations

from typing import Annotated

import pytest
from pydantic import ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.zenoh_settings import DEFAULT_ENDPOINT, ZenohSettings, service_defaults

ROUTER = ZenohSettings(mode="router", listen=["tcp/127.0.0.1:7460"])


class _Service(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_TEST_", env_nested_delimiter="__", extra="forbid"
    )

    zenoh: Annotated[ZenohSettings, service_defaults(ROUTER)] = ROUTER


def test_client_connects_to_the_default_router() -> None:
    assert ZenohSettings.client() == ZenohSettings(mode="client", connect=[DEFAULT_ENDPOINT])
    assert ZenohSettings.client(["tcp/127.0.0.1:7461"]).connect == ["tcp/127.0.0.1:7461"]


def test_nowhere_to_meet_is_refused() -> None:
    with pytest.raises(ValidationError, match="never meet"):
        ZenohSettings()
    with pytest.raises(ValidationError):
        ZenohSettings(mode="server", listen=[DEFAULT_ENDPOINT])  # type: ignore[arg-type]


def test_nested_env_keeps_the_service_defaults_of_unset_keys(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert _Service().zenoh == ROUTER
    monkeypatch.setenv("GAITPREF_TEST_ZENOH__CONNECT", '["tcp/127.0.0.1:7462"]')
    z = _Service().zenoh
    assert (z.mode, z.listen, z.connect) == ("router", ROUTER.listen, ["tcp/127.0.0.1:7462"])
    # keyword arguments and the environment merge key by key
    z = _Service(zenoh={"mode": "peer"}).zenoh
    assert (z.mode, z.connect) == ("peer", ["tcp/127.0.0.1:7462"])


def test_invalid_nested_env_fails_at_construction(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_TEST_ZENOH__LISTEN", "[]")
    with pytest.raises(ValidationError, match="never meet"):
        _Service()
