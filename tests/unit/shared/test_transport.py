"""zenoh plumbing (shared/transport.py): sessions on loopback, refused sessions as errors, the
one session configuration (authentication, TLS)."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest
from pydantic import SecretStr

from shared.errors import ServiceUnavailableError
from shared.transport import open_session, zenoh_config
from shared.zenoh_settings import ZenohSettings


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_client_without_its_router_is_unavailable_naming_the_endpoint() -> None:
    endpoint = f"tcp/127.0.0.1:{_closed_port()}"
    with pytest.raises(ServiceUnavailableError, match="Fix:") as info:
        open_session(ZenohSettings.client([endpoint]))
    assert endpoint in str(info.value)


def test_a_listening_peer_opens_and_closes() -> None:
    endpoint = f"tcp/127.0.0.1:{_closed_port()}"
    with open_session(ZenohSettings(mode="peer", listen=[endpoint])) as session:
        assert str(session.info.zid())

def _get(cfg: object, path: str) -> object:
    return json.loads(cfg.get_json(path))  # type: ignore[attr-defined]


def test_no_credentials_no_authentication() -> None:
    cfg = zenoh_config(ZenohSettings.client(["tcp/127.0.0.1:7447"]))
    assert _get(cfg, "mode") == "client"
    assert _get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is False
    assert _get(cfg, "transport/auth/usrpwd/user") is None
    assert _get(cfg, "transport/link/tls/root_ca_certificate") is None


def test_credentials_go_into_usrpwd(tmp_path: Path) -> None:
    (tmp_path / "pw").write_text("file-secret\n")
    cfg = zenoh_config(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"],
                                     username="operator-alice", password_file=tmp_path / "pw"))
    assert _get(cfg, "transport/auth/usrpwd/user") == "operator-alice"
    assert _get(cfg, "transport/auth/usrpwd/password") == "file-secret"
    cfg = zenoh_config(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"],
                                     username="robot", password=SecretStr("env-secret")))
    assert _get(cfg, "transport/auth/usrpwd/password") == "env-secret"


def test_tls_router_listens_with_its_certificate_client_connects_with_its_own(
    tmp_path: Path,
) -> None:
    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("PEM")
    ca, cert, key = (tmp_path / n for n in ("ca.pem", "cert.pem", "key.pem"))
    tls = "transport/link/tls"
    router = zenoh_config(ZenohSettings(
        mode="router", listen=["tls/127.0.0.1:7447"], tls_root_ca_path=ca,
        tls_certificate_path=cert, tls_private_key_path=key, tls_mutual=True))
    assert _get(router, f"{tls}/root_ca_certificate") == str(ca)
    assert _get(router, f"{tls}/listen_certificate") == str(cert)
    assert _get(router, f"{tls}/listen_private_key") == str(key)
    assert _get(router, f"{tls}/enable_mtls") is True
    client = zenoh_config(ZenohSettings(
        mode="client", connect=["tls/127.0.0.1:7447"], tls_root_ca_path=ca,
        tls_certificate_path=cert, tls_private_key_path=key, tls_mutual=True))
    assert _get(client, f"{tls}/connect_certificate") == str(cert)
    assert _get(client, f"{tls}/connect_private_key") == str(key)
    assert _get(client, f"{tls}/enable_mtls") is True  # else the client sends no certificate
    assert _get(client, f"{tls}/listen_certificate") is None
