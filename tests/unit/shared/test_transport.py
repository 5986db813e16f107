"""zenoh plumbing (shared/transport.py): sessions on loopback, refused sessions as errors."""

from __future__ import annotations

import socket

import pytest

from shared.errors import ServiceUnavailableError
from shared.transport import open_session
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
