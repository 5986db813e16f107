"""zenoh plumbing (shared/transport.py): sessions on loopback, refused sessions as errors, the
one session configuration (authentication, TLS)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr

from services.local.harness import loopback_endpoint
from shared.errors import ServiceUnavailableError
from shared.transport import open_session, zenoh_config
from shared.zenoh_settings import ZenohSettings


def test_a_client_without_its_router_is_unavailable_naming_the_endpoint() -> None:
    endpoint = loopback_endpoint()
    with pytest.raises(ServiceUnavailableError, match="Fix:") as info:
        open_session(ZenohSettings.client([endpoint]))
    assert endpoint in str(info.value)


def test_a_listening_peer_opens_and_closes() -> None:
    endpoint = loopback_endpoint()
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


def test_rejections_parse_guard_and_report_on_a_real_session() -> None:
    import logging
    import threading
    import time

    from shared.schemas.bridge import ErrorReport, TrialControl
    from shared.transport import MAX_MESSAGE_BYTES, Rejections, reliable_publisher, undeclare_all

    endpoint = loopback_endpoint()
    reports: list[ErrorReport] = []
    parsed: list[TrialControl] = []
    malformed: list[tuple[bytes, str]] = []
    got = threading.Event()
    rejections = Rejections(robot_id="r1", source="robot", log=logging.getLogger("test"))

    def on_control(sample: Any) -> None:
        try:
            out = rejections.parse(
                TrialControl, sample, on_malformed=lambda p, why: malformed.append((p, why))
            )
            if out is not None:
                parsed.append(out[0])
                if out[0].command == "stop":
                    raise RuntimeError("handler failed")
        finally:
            got.set()

    def on_error(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        reports.append(ErrorReport.model_validate_json(payload))

    with open_session(ZenohSettings(mode="peer", listen=[endpoint])) as session:
        entities = [reliable_publisher(session, "test/r1/errors")]
        rejections.publisher = entities[0]
        entities.append(session.declare_subscriber("test/r1/errors", on_error))
        entities.append(
            session.declare_subscriber("test/r1/control", rejections.guard(on_control))
        )
        pub = reliable_publisher(session, "test/r1/control")
        entities.append(pub)
        huge = '{"command": "estop", "reason": "' + "x" * MAX_MESSAGE_BYTES + '"}'
        deep = "[" * 5000 + "]" * 5000
        for payload in ('{"command": "estop", "bogus": 1}',
                        TrialControl(command="start").model_dump_json(),
                        TrialControl(command="stop").model_dump_json(), huge, deep):
            got.clear()
            pub.put(payload)
            assert got.wait(5.0), payload
        deadline = time.monotonic() + 5.0
        while len(reports) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        undeclare_all(entities)
    assert [c.command for c in parsed] == ["start", "stop"]
    assert len(malformed) == 3 and b"estop" in malformed[0][0] and "bogus" in malformed[0][1]
    # an oversized message is refused before parsing, but still honoured as an estop (fail safe)
    assert malformed[1][0] == huge.encode() and "over the cap" in malformed[1][1]
    assert malformed[2][0] == deep.encode()
    assert rejections.count == 4
    assert [r.source for r in reports] == ["robot"] * 4
    assert "bogus" in reports[0].reason and "estop" in reports[0].payload_excerpt
    assert reports[1].reason == "RuntimeError: handler failed"
    assert "MAX_MESSAGE_BYTES" in reports[2].reason and "fix:" in reports[2].reason
    assert all(r.key_expr == "test/r1/control" for r in reports)
