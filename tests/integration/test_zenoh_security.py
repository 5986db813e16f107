"""zenoh locked down, with real zenoh routers on loopback: user/password authentication on every
session, the router's access control (shared/zenoh_acl.py), TLS.

The router is ``gaitpref router``'s configuration (``RouterSettings`` with ``users_file`` and
``access``, :func:`services.local.router.router_config`), in this process or as the command;
every client authenticates with a password file, as the services do.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr

from services.local.harness import free_port, gaitpref_process, make_tls_files, wait_port
from services.local.router import RouterSettings, check, router_config
from shared import keys
from shared.errors import ServiceUnavailableError
from shared.transport import open_session
from shared.zenoh_acl import AccessPolicy
from shared.zenoh_settings import ZenohSettings

pytestmark = pytest.mark.integration

ROBOT = "amber-sec"
#: ``monitor`` observes (the inbox of the tests: a session's own puts reach its own subscribers
#: without the router); ``guest`` is a user with no role.
USERS = ("learner", "bridge", "robot", "operator-alice", "operator-bob", "monitor", "guest")
POLICY = AccessPolicy(robot_ids=[ROBOT], operators={"alice": ["exp-a"], "bob": ["exp-b"]})
#: How long a message that must not arrive is waited for, after one that must has arrived [s].
QUIET_S = 0.5


@dataclass
class SecureRouter:
    """A running router with a user/password dictionary and the ACL."""

    endpoint: str
    secrets: Path
    tls: dict[str, Any] = field(default_factory=dict)

    def client(self, user: str | None, *, password: str | None = None) -> ZenohSettings:
        """Client settings of ``user`` (its password file, or ``password``); None = anonymous."""
        fields: dict[str, Any] = {"mode": "client", "connect": [self.endpoint], **self.tls}
        if user is not None:
            fields["username"] = user
            if password is None:
                fields["password_file"] = self.secrets / user
            else:
                fields["password"] = password
        return ZenohSettings(**fields)


def _write_users(workdir: Path) -> tuple[Path, Path]:
    """A password file per user (0600) and the router's dictionary of them."""
    secrets = workdir / "secrets"
    secrets.mkdir()
    lines = []
    for k, user in enumerate(USERS):
        password = f"pw-{k}-{time.monotonic_ns()}"
        (secrets / user).write_text(password + "\n")
        (secrets / user).chmod(0o600)
        lines.append(f"{user}:{password}\n")
    users_file = workdir / "users"
    users_file.write_text("".join(lines))
    users_file.chmod(0o600)
    return users_file, secrets


@contextmanager
def secure_router(workdir: Path, *, tls: bool = False,
                  policy: AccessPolicy | None = POLICY) -> Iterator[SecureRouter]:
    """A zenoh router on a free loopback port that authenticates and filters every session."""
    users_file, secrets = _write_users(workdir)
    router_tls: dict[str, Any] = {}
    client_tls: dict[str, Any] = {}
    scheme = "tcp"
    if tls:
        files = make_tls_files(workdir / "tls")
        scheme = "tls"
        router_tls = {"tls_root_ca_path": files.ca_path, "tls_certificate_path": files.cert_path,
                      "tls_private_key_path": files.key_path}
        client_tls = {"tls_root_ca_path": files.ca_path}
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    settings = RouterSettings(zenoh=ZenohSettings(mode="router", listen=[endpoint], **router_tls),
                              users_file=users_file, access=policy)
    import zenoh

    with zenoh.open(router_config(settings)):
        yield SecureRouter(endpoint=endpoint, secrets=secrets, tls=client_tls)


@pytest.fixture(scope="module")
def router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SecureRouter]:
    with secure_router(tmp_path_factory.mktemp("zenoh-sec")) as r:
        yield r


@pytest.fixture(scope="module")
def sessions(router: SecureRouter) -> Iterator[dict[str, Any]]:
    """One authenticated session per user, closed after the module."""
    opened = {user: open_session(router.client(user)) for user in USERS}
    try:
        yield opened
    finally:
        for s in opened.values():
            s.close()


class Inbox:
    """Every (key, payload) put under ``gaitpref/**`` as delivered to one session."""

    def __init__(self, session: Any) -> None:
        self._cond = threading.Condition()
        self.got: list[tuple[str, str]] = []
        self._sub = session.declare_subscriber(f"{keys.ZENOH_PREFIX}/**", self._on)

    def _on(self, sample: Any) -> None:
        with self._cond:
            self.got.append((str(sample.key_expr), sample.payload.to_string()))
            self._cond.notify_all()

    def wait(self, item: tuple[str, str], timeout_s: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: item in self.got, timeout=timeout_s)

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def inbox(sessions: dict[str, Any]) -> Iterator[Inbox]:
    box = Inbox(sessions["monitor"])
    time.sleep(0.3)  # the subscription reaches the router
    try:
        yield box
    finally:
        box.close()


def _rk(leaf: str) -> str:
    return keys.robot_key(ROBOT, leaf)


# ---- authentication --------------------------------------------------------------------------

def test_an_unauthenticated_session_is_refused(router: SecureRouter) -> None:
    for settings in (router.client(None), router.client("learner", password="wrong"),
                     router.client("mallory", password="guess")):
        t0 = time.monotonic()
        with pytest.raises(ServiceUnavailableError, match="Fix:"):
            open_session(settings)
        assert time.monotonic() - t0 < 5.0  # refused at once, not retried
    with open_session(router.client("learner")) as session:
        assert list(session.info.routers_zid())


def test_a_session_with_credentials_cannot_join_an_open_router() -> None:
    # zenoh refuses usrpwd on one side only: an open router is no place for the roles.
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    learner = ZenohSettings(mode="client", connect=[endpoint], username="learner",
                            password=SecretStr("x"))
    with open_session(ZenohSettings(mode="router", listen=[endpoint])), \
            pytest.raises(ServiceUnavailableError):
        open_session(learner)


# ---- access control --------------------------------------------------------------------------

ALLOWED = [
    ("learner", _rk(keys.GAIT_LEAF)),
    ("learner", _rk(keys.CONTROL_LEAF)),
    ("learner", _rk(keys.ESTOP_LEAF)),
    ("operator-alice", _rk(keys.ESTOP_LEAF)),
    ("robot", _rk(keys.ROBOT_STATUS_LEAF)),
    ("robot", _rk(keys.ROBOT_TELEMETRY_LEAF)),
    ("bridge", _rk(keys.ROBOT_CONTROL_LEAF)),
    ("bridge", _rk(keys.TRIAL_SUMMARY_LEAF)),
    ("learner", keys.experiment_key("exp-a", keys.EXPERIMENT_STATE_LEAF)),
    ("operator-alice", keys.preference_key("exp-a", "alice")),
    ("operator-bob", keys.preference_key("exp-b", "bob")),
]
DENIED = [
    ("operator-alice", _rk(keys.GAIT_LEAF)),  # only the learner drives gaits
    ("operator-alice", _rk(keys.CONTROL_LEAF)),  # ... and trial control
    ("robot", _rk(keys.CONTROL_LEAF)),
    ("guest", _rk(keys.ESTOP_LEAF)),  # not an operator
    ("learner", _rk(keys.ROBOT_STATUS_LEAF)),  # only the robot reports its status
    ("bridge", _rk(keys.ROBOT_TELEMETRY_LEAF)),
    ("operator-alice", _rk(keys.ROBOT_GAIT_LEAF)),  # past the bridge
    ("operator-alice", _rk(keys.TRIAL_SUMMARY_LEAF)),  # forged summaries
    ("robot", _rk(keys.GAIT_LEAF)),
    ("learner", _rk(keys.ROBOT_HEARTBEAT_LEAF)),
    ("operator-alice", keys.experiment_key("exp-a", keys.EXPERIMENT_STATE_LEAF)),
    ("learner", keys.experiment_key("exp-a", keys.EXPERIMENT_PREFERENCE_LEAF)),
    ("learner", keys.preference_key("exp-a", "alice")),
    ("operator-alice", keys.experiment_key("exp-a", keys.EXPERIMENT_PREFERENCE_LEAF)),  # no name
    ("operator-alice", keys.preference_key("exp-a", "bob")),  # as another operator
    ("operator-alice", keys.robot_key("other-robot", keys.ESTOP_LEAF)),  # not in the policy
    ("guest", "gaitpref/anything"),
]


@pytest.mark.parametrize(("user", "key"), ALLOWED)
def test_an_allowed_put_arrives(sessions: dict[str, Any], inbox: Inbox, user: str,
                                key: str) -> None:
    sessions[user].put(key, f"from {user}")
    assert inbox.wait((key, f"from {user}")), f"{user} on {key} did not arrive"


@pytest.mark.parametrize(("user", "key"), DENIED)
def test_a_denied_put_never_arrives(sessions: dict[str, Any], inbox: Inbox, user: str,
                                    key: str) -> None:
    sessions[user].put(key, f"from {user}")  # accepted by the publisher: dropped by the router
    marker = (_rk(keys.ESTOP_LEAF), f"after {user} {key}")
    sessions["learner"].put(*marker)  # an allowed message sent after it, as a clock
    assert inbox.wait(marker)
    time.sleep(QUIET_S)
    assert (key, f"from {user}") not in inbox.got


def test_without_the_acl_the_same_put_arrives(tmp_path: Path) -> None:
    # The control experiment of the denied puts: authenticated but unfiltered, it arrives.
    with secure_router(tmp_path, policy=None) as r, open_session(r.client("monitor")) as watch, \
            open_session(r.client("operator-alice")) as alice:
        box = Inbox(watch)
        time.sleep(0.3)
        alice.put(_rk(keys.GAIT_LEAF), "gait from alice")
        assert box.wait((_rk(keys.GAIT_LEAF), "gait from alice"))
        box.close()


def test_a_declared_publisher_is_filtered_too(sessions: dict[str, Any], inbox: Inbox) -> None:
    # The services declare publishers once; the router filters their puts the same way.
    key = _rk(keys.CONTROL_LEAF)
    denied = sessions["operator-alice"].declare_publisher(key)
    allowed = sessions["learner"].declare_publisher(key)
    try:
        # not at once: a client's publisher sends only to subscribers the router declared to
        # it, so the ACL must let those declarations through (or every publisher goes quiet)
        time.sleep(1.0)
        denied.put("start from alice")
        allowed.put("start from learner")
        assert inbox.wait((key, "start from learner"))
        time.sleep(QUIET_S)
        assert (key, "start from alice") not in inbox.got
    finally:
        denied.undeclare()
        allowed.undeclare()


def test_an_operator_cannot_publish_another_experiments_preferences(
    sessions: dict[str, Any], inbox: Inbox,
) -> None:
    alice_a, alice_b = keys.preference_key("exp-a", "alice"), keys.preference_key("exp-b", "alice")
    bob_a, bob_b = keys.preference_key("exp-a", "bob"), keys.preference_key("exp-b", "bob")
    sessions["operator-alice"].put(alice_b, "alice on exp-b")
    sessions["operator-bob"].put(bob_a, "bob on exp-a")
    sessions["operator-alice"].put(alice_a, "alice on exp-a")
    sessions["operator-bob"].put(bob_b, "bob on exp-b")
    assert inbox.wait((alice_a, "alice on exp-a"))
    assert inbox.wait((bob_b, "bob on exp-b"))
    time.sleep(QUIET_S)
    assert (alice_b, "alice on exp-b") not in inbox.got
    assert (bob_a, "bob on exp-a") not in inbox.got


def test_liveliness_and_queries_work_for_their_owners_only(sessions: dict[str, Any]) -> None:
    alive = f"{keys.ROBOTS_PREFIX}/{ROBOT}/alive/**"
    info = _rk(keys.ROBOT_INFO_LEAF)
    events: list[tuple[str, str]] = []
    watch = sessions["bridge"].liveliness().declare_subscriber(
        alive, lambda s: events.append((str(s.key_expr), str(s.kind))))
    entities = [watch]
    try:
        time.sleep(0.2)
        entities.append(sessions["robot"].liveliness().declare_token(
            _rk(keys.ALIVE_ROBOT_LEAF)))
        entities.append(sessions["operator-alice"].liveliness().declare_token(
            _rk(keys.ALIVE_BRIDGE_LEAF)))  # a forged bridge token
        entities.append(sessions["robot"].declare_queryable(
            info, lambda q: q.reply(info, "robot's info")))
        entities.append(sessions["operator-alice"].declare_queryable(
            info, lambda q: q.reply(info, "forged info")))  # a forged robot
        time.sleep(0.5)
        tokens = {str(r.ok.key_expr) for r in sessions["learner"].liveliness().get(
            alive, timeout=2.0) if r.ok is not None}
        assert tokens == {_rk(keys.ALIVE_ROBOT_LEAF)}
        assert (_rk(keys.ALIVE_ROBOT_LEAF), "SampleKind.PUT") in events
        assert not any(k == _rk(keys.ALIVE_BRIDGE_LEAF) for k, _ in events)
        replies = [r.ok.payload.to_string() for r in sessions["learner"].get(info, timeout=2.0)
                   if r.ok is not None]
        assert replies == ["robot's info"]
    finally:
        for ent in reversed(entities):
            ent.undeclare()


# ---- TLS -------------------------------------------------------------------------------------

def test_tls_router_authenticates_over_tls_only(tmp_path: Path) -> None:
    with secure_router(tmp_path, tls=True) as r:
        assert r.endpoint.startswith("tls/")
        with open_session(r.client("learner")) as session:
            assert list(session.info.routers_zid())
        with pytest.raises(ServiceUnavailableError):
            open_session(r.client(None))  # TLS alone is not enough: no credentials
        plain = r.endpoint.replace("tls/", "tcp/", 1)
        with pytest.raises(ServiceUnavailableError):
            open_session(ZenohSettings(mode="client", connect=[plain], username="learner",
                                       password_file=r.secrets / "learner"))


# ---- the locked-down deployment: gaitpref router, and the bridge as one of its clients -----

def test_router_settings_refuse_an_acl_without_authentication(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="users_file"):
        RouterSettings(access=POLICY)


def test_gaitpref_router_command_authenticates_and_filters(tmp_path: Path) -> None:
    users_file, secrets = _write_users(tmp_path)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {"GAITPREF_ROUTER_USERS_FILE": str(users_file),
           "GAITPREF_ROUTER_ACCESS": POLICY.model_dump_json()}
    with gaitpref_process(["router", "--listen", endpoint], env=env,
                          log_path=tmp_path / "router.log"):
        wait_port(port)
        with pytest.raises(ServiceUnavailableError, match="no zenoh router"):
            check(connect=[endpoint], timeout_s=2.0)  # anonymous: refused
        monitor = ZenohSettings(mode="client", connect=[endpoint], username="monitor",
                                password_file=secrets / "monitor")
        assert check(connect=[endpoint], client=monitor).startswith("router ")
        r = SecureRouter(endpoint=endpoint, secrets=secrets)
        with open_session(r.client("monitor")) as watch, \
                open_session(r.client("operator-alice")) as alice, \
                open_session(r.client("learner")) as learner:
            box = Inbox(watch)
            time.sleep(0.3)
            alice.put(_rk(keys.GAIT_LEAF), "gait from alice")
            learner.put(_rk(keys.GAIT_LEAF), "gait from learner")
            assert box.wait((_rk(keys.GAIT_LEAF), "gait from learner"))
            time.sleep(QUIET_S)
            assert (_rk(keys.GAIT_LEAF), "gait from alice") not in box.got
            box.close()


def test_a_trial_runs_through_the_locked_down_router(tmp_path: Path) -> None:
    """The bridge, the simulated robot and the learner, each a client with its own user, run a
    trial through the authenticating, filtering router; an operator's gait and trial control
    never reach the bridge, its emergency stop does."""
    from services.robot_bridge.bridge import Bridge
    from services.robot_bridge.gaits import command_from_released
    from services.robot_bridge.settings import BridgeSettings, SimRobotSettings
    from services.robot_bridge.sim_robot import SimRobot
    from shared import released_gaits
    from shared.robot_client import RobotClient
    from shared.schemas.bridge import TrialSummary

    with secure_router(tmp_path) as r, ExitStack() as stack:
        bs = BridgeSettings(robot_id=ROBOT, zenoh=r.client("bridge"))
        rs = SimRobotSettings(robot_id=ROBOT, zenoh=r.client("robot"))
        stack.enter_context(Bridge(stack.enter_context(open_session(bs.zenoh)), bs))
        stack.enter_context(SimRobot(stack.enter_context(open_session(rs.zenoh)), rs))
        learner = stack.enter_context(RobotClient(
            stack.enter_context(open_session(r.client("learner"))), ROBOT))
        assert "alive" in check(connect=[r.endpoint], alive="robot", robot_id=ROBOT,
                                client=r.client("monitor"), timeout_s=10.0)
        a_star = released_gaits.entry("amber_p", 19)
        summary = learner.run_trial(command_from_released(a_star, trial_id="sec-1", n_steps=3),
                                    timeout_s=120.0)
        assert isinstance(summary, TrialSummary) and summary.walked, summary
        assert summary.steps_taken >= 3
        # an operator cannot drive the robot: its gait is dropped by the router, never refused
        alice = stack.enter_context(RobotClient(
            stack.enter_context(open_session(r.client("operator-alice"))), ROBOT))
        # trial/query is the learner's: it gets the summary, an operator gets no answer
        got = learner.query_trial("sec-1")
        assert got is not None and got.status == "finished" and got.summary == summary
        assert alice.query_trial("sec-1", timeout_s=1.0) is None
        alice.send_gait(command_from_released(a_star, trial_id="sec-alice", n_steps=3))
        time.sleep(1.0)
        assert not any(s.trial_id == "sec-alice" for s in learner.states)
        assert not any(s.trial_id == "sec-alice" for s in alice.states)
        # ... but may stop one: its estop (on the estop key) ends the learner's running trial
        learner.send_gait(command_from_released(a_star, trial_id="sec-2", n_steps=2000))
        learner.wait_state("sec-2", "accepted")
        learner.control("start", "sec-2")
        learner.wait_state("sec-2", "running")
        alice.control("stop", "sec-2")  # trial control is the learner's: dropped by the router
        time.sleep(1.0)
        assert not any(s.trial_id == "sec-2" for s in learner.summaries)  # still walking
        alice.estop("operator alice pressed the button")
        summary = learner.wait_summary("sec-2", timeout_s=10.0)
        assert summary.outcome == "estopped" and summary.steps_taken < 2000
