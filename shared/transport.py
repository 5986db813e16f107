"""zenoh plumbing shared by every service: session config, QoS publishers, payload parsing,
the rejections of a robot-protocol node (:class:`Rejections`), the blocking protocol-client base
(:class:`JsonInbox`) and :func:`serve`."""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypeVar

from pydantic import BaseModel, ValidationError

from shared.schemas.bridge import ErrorReport, clip_reason, payload_excerpt
from shared.zenoh_settings import ZenohSettings

if TYPE_CHECKING:
    import zenoh

M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")

log = logging.getLogger("gaitpref.transport")


def zenoh_config(settings: ZenohSettings, *, base: zenoh.Config | None = None) -> zenoh.Config:
    """The :class:`zenoh.Config` of a session: the one place sessions are configured.

    Explicit endpoints and multicast scouting as configured; user/password authentication
    (``transport/auth/usrpwd``) when ``settings.username`` is set; TLS
    (``transport/link/tls``) when a CA or a certificate is set: a router's certificate is
    its listening one, a client's its own for mutual TLS.

    Args:
        settings: how this process joins the network.
        base: a configuration to complete (e.g. a router's JSON5 file), default an empty one.
    """
    import zenoh

    cfg = base if base is not None else zenoh.Config()

    def put(path: str, value: object) -> None:
        cfg.insert_json5(path, json.dumps(value))

    put("mode", settings.mode)
    put("scouting/multicast/enabled", settings.multicast_scouting)
    put("listen/endpoints", settings.listen)
    put("connect/endpoints", settings.connect)
    secret = settings.secret()
    if settings.username is not None and secret is not None:
        put("transport/auth/usrpwd/user", settings.username)
        put("transport/auth/usrpwd/password", secret.get_secret_value())
    if settings.tls:
        tls = "transport/link/tls"
        if settings.tls_root_ca_path is not None:
            put(f"{tls}/root_ca_certificate", str(settings.tls_root_ca_path))
        if settings.tls_certificate_path is not None:
            side = "listen" if settings.mode == "router" else "connect"
            put(f"{tls}/{side}_certificate", str(settings.tls_certificate_path))
            put(f"{tls}/{side}_private_key", str(settings.tls_private_key_path))
        # a client sends its certificate only with enable_mtls set on its side too
        put(f"{tls}/enable_mtls", settings.tls_mutual)
    return cfg


def stop_on_signals(stop: threading.Event) -> None:
    """Make SIGTERM and SIGINT set ``stop`` (a clean shutdown of a service's ``run``).

    Only from the main thread (Python's rule); elsewhere the caller owns shutdown.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _sig, _frame: stop.set())


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session (close it, or use it in ``with``).

    Raises:
        ServiceUnavailableError: zenoh refused to open it (a client whose router is not up, an
            endpoint already in use), with the endpoints to check.
    """
    import zenoh

    from shared.errors import ServiceUnavailableError

    try:
        return zenoh.open(zenoh_config(settings))
    except zenoh.ZError as exc:
        reason = str(exc).split("  at ", 1)[0].strip()
        # zenoh says the same when the router refuses the credentials: name both causes
        auth = ("; a router with users_file refuses sessions without credentials: set the "
                "username (the role) and password_file" if settings.username is None else
                f"; or check the password of user {settings.username!r} (a router without "
                "users_file refuses any credentials)")
        raise ServiceUnavailableError(
            f"zenoh ({settings.mode}, listen {settings.listen}, connect {settings.connect}): "
            f"{reason} Fix: start the router (gaitpref bridge or gaitpref router) or check the "
            f"connect/listen endpoints{auth if settings.connect else ''}"
        ) from None


def reliable_publisher(
    session: zenoh.Session, key: str, *, urgent: bool = False, command: bool = False
) -> Any:
    """Publisher for commands and state: reliable, congestion control BLOCK (never dropped).

    ``command`` (gait commands) sends express (not batched) at interactive-high priority;
    ``urgent`` (trial control, emergency stop) sends express at real-time priority.
    """
    import zenoh

    if urgent:
        priority = zenoh.Priority.REAL_TIME
    elif command:
        priority = zenoh.Priority.INTERACTIVE_HIGH
    else:
        priority = zenoh.Priority.DATA
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=priority,
        express=urgent or command,
    )


def telemetry_publisher(session: zenoh.Session, key: str) -> Any:
    """Publisher for telemetry: congestion control DROP, so a slow listener never stalls the
    robot (a dropped batch shows up as a sequence gap at the listener)."""
    import zenoh

    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
        congestion_control=zenoh.CongestionControl.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.DATA_HIGH,
    )


def parse_json(model: type[M], payload: bytes) -> M:
    """Validate a JSON payload against a schema (raises ``ValidationError`` or ``ValueError``)."""
    return model.model_validate_json(payload)


def describe_error(exc: Exception) -> str:
    """One-line reason of a rejected payload."""
    if isinstance(exc, ValidationError):
        parts = []
        for err in exc.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ())) or "<payload>"
            parts.append(f"{loc}: {err.get('msg', '')}")
        more = f" (+{exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
        return "; ".join(parts) + more
    return f"{type(exc).__name__}: {exc}"


def error_report(
    *, robot_id: str, source: Literal["bridge", "robot"], key_expr: str, reason: str,
    payload: bytes = b"", trial_id: str | None = None,
) -> ErrorReport:
    """The :class:`ErrorReport` of a rejected message."""
    return ErrorReport(
        robot_id=robot_id,
        source=source,
        key_expr=key_expr,
        reason=reason,
        trial_id=trial_id,
        payload_excerpt=payload_excerpt(payload),
        t_unix_s=time.time(),
    )


def sample_payload(sample: Any) -> bytes:
    """The bytes of a received zenoh ``sample`` (``b""`` if it has no readable payload: such a
    sample is itself malformed)."""
    try:
        return bytes(sample.payload.to_bytes())
    except Exception:  # whatever zenoh raises, the payload is unreadable
        return b""


#: The largest message a robot-protocol node parses (a gait command is about 1.3 KB); a larger
#: payload is rejected before it is parsed, so a flood of huge messages costs no parsing.
MAX_MESSAGE_BYTES = 64 * 1024


class Rejections:
    """The messages one node of the robot protocol (the bridge or the robot's controller)
    rejects: each is clipped to a reason, logged, counted and published as an
    :class:`ErrorReport` on the node's ``errors`` key. Its handlers run inside :meth:`guard`
    and parse their payloads with :meth:`parse`, so no payload can crash the node.

    Args:
        robot_id: the robot the node serves.
        source: ``"bridge"`` or ``"robot"`` (the reports' ``source``).
        log: the node's logger.
    """

    def __init__(
        self, *, robot_id: str, source: Literal["bridge", "robot"], log: logging.Logger
    ) -> None:
        self.robot_id = robot_id
        self.source: Literal["bridge", "robot"] = source
        self.log = log
        #: The publisher of the node's ``errors`` key (set when the node starts).
        self.publisher: Any = None
        #: Messages rejected so far.
        self.count = 0

    def reject(
        self, key: str, reason: str, payload: bytes = b"", trial_id: str | None = None
    ) -> None:
        """Log and publish the rejection of ``payload`` received on ``key``."""
        self.count += 1
        reason = clip_reason(reason)
        self.log.warning("rejected message on %s: %s", key, reason)
        report = error_report(
            robot_id=self.robot_id, source=self.source, key_expr=key, reason=reason,
            payload=payload, trial_id=trial_id,
        )
        self.publisher.put(report.model_dump_json())

    def guard(self, fn: Callable[[zenoh.Sample], None]) -> Callable[[Any], None]:
        """Wrap a handler: any failure becomes a logged, published rejection, never a crash."""

        def handler(sample: zenoh.Sample) -> None:
            try:
                fn(sample)
            except Exception as exc:  # the node must outlive any payload
                self.reject(str(sample.key_expr), describe_error(exc), sample_payload(sample))

        return handler

    def parse(
        self, model: type[M], sample: zenoh.Sample, *,
        on_malformed: Callable[[bytes, str], None] | None = None,
    ) -> tuple[M, bytes] | None:
        """``(message, payload)`` of ``sample`` validated against ``model``; None once a
        malformed payload is rejected (after ``on_malformed(payload, reason)``, e.g. the fail-safe
        emergency stop of a malformed ``estop``)."""
        payload = sample_payload(sample)
        try:
            if len(payload) > MAX_MESSAGE_BYTES:
                raise ValueError(
                    f"payload: is {len(payload)} bytes, over the cap of {MAX_MESSAGE_BYTES} bytes "
                    f"(MAX_MESSAGE_BYTES); fix: send one {model.__name__} message (a gait "
                    "command is about 1.3 KB)"
                )
            return parse_json(model, payload), payload
        except (ValueError, RecursionError) as exc:
            reason = describe_error(exc)
            if on_malformed is not None:
                # (one nested too deep to read even for the fail-safe is only rejected)
                with contextlib.suppress(RecursionError):
                    on_malformed(payload, reason)
            self.reject(str(sample.key_expr), reason, payload)
            return None


def undeclare_all(entities: list[Any], *, timeout_s: float = 2.0) -> None:
    """Undeclare zenoh entities in reverse order of declaration and clear the list.

    A publisher still inside a ``put`` on another thread (a callback, a watchdog) is borrowed:
    zenoh-python raises ``RuntimeError("Already borrowed")``. Such an entity is retried until the
    other thread lets go, at most ``timeout_s``; one still held after that is left for the
    session's own close, which releases everything it declared.
    """
    deadline = time.monotonic() + timeout_s
    for ent in reversed(entities):
        while True:
            try:
                ent.undeclare()
                break
            except RuntimeError as exc:
                if "borrow" not in str(exc) or time.monotonic() > deadline:
                    log.warning("could not undeclare %r: %s", ent, exc)
                    break
                time.sleep(0.005)
    entities.clear()


def serve(
    settings: ZenohSettings,
    node: Callable[[zenoh.Session], Any],
    *,
    stop: threading.Event | None = None,
) -> None:
    """Open a session, run ``node(session)`` (a context manager) until ``stop`` or SIGTERM."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    with open_session(settings) as session, node(session):
        stop.wait()


class JsonInbox:
    """Base of the blocking protocol clients: JSON subscriptions recorded in lists, and waiting.

    Subclasses declare their publishers and call :meth:`_subscribe` in ``start()``; every
    declared entity is undeclared by :meth:`close` (also on leaving a ``with`` block).

    Args:
        session: an open zenoh session (owned by the caller).
        peer: what the client talks to, for the timeout message (e.g. ``robot amber3m-sim``).
        fix: what to check when no answer comes.
    """

    def __init__(self, session: zenoh.Session, *, peer: str, fix: str) -> None:
        self.session = session
        self._peer = peer
        self._fix = fix
        self._cond = threading.Condition()
        self._entities: list[Any] = []

    def start(self) -> JsonInbox:
        return self

    def close(self) -> None:
        undeclare_all(self._entities)

    def __enter__(self) -> Any:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _subscribe(
        self,
        key: str,
        model: type[M],
        store: list[M],
        on_message: Callable[[M], None] | None = None,
        *,
        accept: Callable[[M], bool] | None = None,
        max_kept: int | None = None,
    ) -> None:
        """Record every valid ``model`` message on ``key`` in ``store`` (invalid ones dropped).

        Args:
            accept: keep only the messages it returns True for (called under the inbox's lock,
                so it sees what the sending methods registered before they published).
            max_kept: keep at most this many, dropping the oldest (bounded memory whatever
                arrives).
        """

        def handler(sample: Any) -> None:
            try:
                msg = model.model_validate_json(sample.payload.to_bytes())
            except ValueError:
                return
            with self._cond:
                if accept is not None and not accept(msg):
                    return
                store.append(msg)
                if max_kept is not None and len(store) > max_kept:
                    del store[: len(store) - max_kept]
                self._cond.notify_all()
            if on_message is not None:
                on_message(msg)

        self._entities.append(self.session.declare_subscriber(key, handler))

    def wait_for(self, predicate: Callable[[], T | None], timeout_s: float) -> T:
        """Block until ``predicate()`` returns something other than None.

        Raises:
            ServiceUnavailableError: if it does not within ``timeout_s``.
        """
        from shared.errors import ServiceUnavailableError

        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                got = predicate()
                if got is not None:
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ServiceUnavailableError(
                        f"{self._peer}: no answer within {timeout_s:g} s. Fix: {self._fix}"
                    )
                self._cond.wait(left)
