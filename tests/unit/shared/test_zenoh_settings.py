"""The one zenoh settings type (shared/zenoh_settings.py), embedded in each service's settings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import pytest
from pydantic import SecretStr, ValidationError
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


# ---- authentication and TLS ------------------------------------------------------------------

def test_credentials_from_a_secret_file_or_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    secret = tmp_path / "learner.secret"
    secret.write_text("s3cret \n")
    z = ZenohSettings(mode="client", connect=[DEFAULT_ENDPOINT], username="learner",
                      password_file=secret)
    assert z.secret() == SecretStr("s3cret")  # trimmed, as the router trims its dictionary
    assert "s3cret" not in repr(z)
    monkeypatch.setenv("GAITPREF_TEST_ZENOH__MODE", "client")
    monkeypatch.setenv("GAITPREF_TEST_ZENOH__USERNAME", "robot")
    monkeypatch.setenv("GAITPREF_TEST_ZENOH__PASSWORD", "from-env")
    z = _Service().zenoh
    assert (z.username, z.secret()) == ("robot", SecretStr("from-env"))
    assert "from-env" not in repr(z)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"username": "learner"}, "without a password"),
        ({"password": "x"}, "without a username"),
        ({"username": "learner", "password": "x", "password_file": "/x"}, "only one"),
        ({"username": "a:b", "password": "x"}, "has a ':'"),
        ({"username": "learner", "password_file": "/nonexistent/secret"}, "password_file"),
        ({"username": "bridge", "password": "x", "mode": "router",
          "listen": ["tcp/127.0.0.1:7447"]}, "relays"),
    ],
)
def test_bad_credentials_are_refused_naming_the_fix(fields: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        ZenohSettings(**{"mode": "client", "connect": [DEFAULT_ENDPOINT], **fields})


def test_an_empty_password_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValidationError, match="is empty"):
        ZenohSettings.model_validate(
            {"mode": "client", "connect": [DEFAULT_ENDPOINT], "username": "learner",
             "password_file": tmp_path / "empty"})


def test_tls_settings_are_consistent(tmp_path: Path) -> None:
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("PEM")
    ca, cert, key = (tmp_path / n for n in ("ca.pem", "cert.pem", "key.pem"))
    tls_ep = ["tls/127.0.0.1:7447"]
    assert ZenohSettings(mode="client", connect=tls_ep, tls_root_ca_path=ca).tls
    assert ZenohSettings(mode="router", listen=tls_ep, tls_root_ca_path=ca,
                         tls_certificate_path=cert, tls_private_key_path=key).tls
    with pytest.raises(ValidationError, match="every endpoint is tls/"):
        ZenohSettings(mode="client", connect=[DEFAULT_ENDPOINT], tls_root_ca_path=ca)
    with pytest.raises(ValidationError, match="with TLS off"):
        ZenohSettings(mode="client", connect=tls_ep)
    with pytest.raises(ValidationError, match="go together"):
        ZenohSettings(mode="client", connect=tls_ep, tls_root_ca_path=ca,
                      tls_certificate_path=cert)
    with pytest.raises(ValidationError, match="needs its certificate"):
        ZenohSettings(mode="router", listen=tls_ep, tls_root_ca_path=ca)
    with pytest.raises(ValidationError, match="tls_mutual needs"):
        ZenohSettings(mode="client", connect=tls_ep, tls_root_ca_path=ca, tls_mutual=True)
    with pytest.raises(ValidationError, match="not a readable file"):
        ZenohSettings(mode="client", connect=tls_ep, tls_root_ca_path=tmp_path / "none.pem")
