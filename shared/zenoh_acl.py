"""Who may publish what on the zenoh network: the router's access control, built in one place.

The router (``gaitpref router``) authenticates every session with a user name and password
(zenoh ``transport.auth.usrpwd``) and filters every message with the ``access_control`` section
that :func:`access_control` builds from the key expressions of :mod:`shared.keys`. User names
are roles:

* ``learner`` (the experiment service): gait commands and trial control (``gait``,
  ``control``), emergency stops (``estop``), the experiments' ``state`` (also as a
  queryable), ``ack`` and ``errors``; the only one that may query ``trial/query``;
* ``bridge``: the trial's ``trial/state`` and ``trial/summary``, ``errors``, and the relayed
  ``robot/gait``, ``robot/control``, ``robot/heartbeat``; the ``trial/query`` queryable; the
  liveliness token ``alive/bridge``;
* ``robot`` (the robot-side controller, real or simulated): ``robot/telemetry``,
  ``robot/status``, ``errors``, the ``robot/info`` queryable, the token ``alive/robot``;
* ``operator-<name>``: ``preference/<name>`` of the experiments :class:`AccessPolicy` lists for
  that operator (so the key names the authenticated operator, see
  :func:`shared.keys.preference_key`), and ``estop`` of every robot.

Everything else is denied (``default_permission: deny``): a session of any other user may only
observe, and a session without valid credentials is refused by the router before any message.
Every authenticated session may observe: subscribe, watch liveliness, query the experiments
and the robots' queryables except the learner's own (:data:`ROBOT_QUERIERS`), and receive what
is delivered under ``gaitpref/**`` (messages and the declarations of subscribers and
queryables, without which a publisher stops sending).

zenoh checks every message twice at the router, on *ingress* from the sender and on *egress*
to each receiver, and both must be allowed; a rule applies when one of its key expressions
includes the message's. A denied put is dropped silently (the publisher sees no error).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from shared import keys

if TYPE_CHECKING:
    import zenoh

LEARNER_USER = "learner"
BRIDGE_USER = "bridge"
ROBOT_USER = "robot"
OPERATOR_USER_PREFIX = "operator-"

#: Roles with a fixed user name, and the robot leaves each may publish (put).
ROBOT_LEAF_PUBLISHERS: dict[str, tuple[str, ...]] = {
    keys.GAIT_LEAF: (LEARNER_USER,),
    keys.CONTROL_LEAF: (LEARNER_USER,),
    keys.TRIAL_STATE_LEAF: (BRIDGE_USER,),
    keys.TRIAL_SUMMARY_LEAF: (BRIDGE_USER,),
    keys.ERRORS_LEAF: (BRIDGE_USER, ROBOT_USER),
    keys.ROBOT_GAIT_LEAF: (BRIDGE_USER,),
    keys.ROBOT_CONTROL_LEAF: (BRIDGE_USER,),
    keys.ROBOT_HEARTBEAT_LEAF: (BRIDGE_USER,),
    keys.ROBOT_TELEMETRY_LEAF: (ROBOT_USER,),
    keys.ROBOT_STATUS_LEAF: (ROBOT_USER,),
}
#: ``estop``: the learner and every operator.
ESTOP_PUBLISHERS: tuple[str, ...] = (LEARNER_USER,)
#: Liveliness tokens: the one role that may declare each.
ROBOT_TOKEN_OWNERS: dict[str, str] = {
    keys.ALIVE_BRIDGE_LEAF: BRIDGE_USER,
    keys.ALIVE_ROBOT_LEAF: ROBOT_USER,
}
#: Queryables: the one role that may answer each.
ROBOT_QUERYABLE_OWNERS: dict[str, str] = {
    keys.ROBOT_INFO_LEAF: ROBOT_USER,
    keys.TRIAL_QUERY_LEAF: BRIDGE_USER,
}
#: Queryables only these roles may query (a trial's status is the learner's business); every
#: authenticated session may query the others.
ROBOT_QUERIERS: dict[str, tuple[str, ...]] = {keys.TRIAL_QUERY_LEAF: (LEARNER_USER,)}
#: Experiment leaves the learner publishes (``preference`` is the operators').
EXPERIMENT_LEARNER_LEAVES: tuple[str, ...] = (
    keys.EXPERIMENT_STATE_LEAF,
    keys.EXPERIMENT_ACK_LEAF,
    keys.EXPERIMENT_ERRORS_LEAF,
)

_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")


def _check_name(value: str) -> str:
    if not value or not set(value) <= _NAME_CHARS:
        raise ValueError(
            f"{value!r} is not a plain name: use letters, digits, '.', '-' or '_' (e.g. 'alice')"
        )
    return value


def _check_robot_id(value: str) -> str:
    return value if value == "*" else _check_name(value)


PlainName = Annotated[str, AfterValidator(_check_name)]
RobotIdPattern = Annotated[str, AfterValidator(_check_robot_id)]


def operator_user(name: str) -> str:
    """The user name of operator ``name`` (``operator-<name>``).

    Raises:
        InputError: if ``name`` is not a plain name.
    """
    from shared.errors import InputError

    try:
        return OPERATOR_USER_PREFIX + _check_name(name)
    except ValueError as exc:
        raise InputError("operator", str(exc), "name operators with plain names") from None


class AccessPolicy(BaseModel):
    """What the router allows beyond the fixed roles: robots, operators and their experiments.

    Built from ``GAITPREF_ROUTER_ACCESS='{"operators": {"alice": ["amber-2026-01"]}}'`` or a
    JSON file (``gaitpref router --access-policy``).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: Robot ids whose keys the roles may use; ``"*"`` = every robot id.
    robot_ids: list[RobotIdPattern] = Field(default_factory=lambda: ["*"], min_length=1)
    #: Operator name -> the experiment ids that operator may send preferences for.
    operators: dict[PlainName, list[PlainName]] = Field(default_factory=dict)


def _rule(
    rule_id: str, flows: list[str], messages: list[str], key_exprs: list[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": sorted(set(key_exprs)),
    }


def _robot_keys(robot_ids: list[str], leaf: str) -> list[str]:
    assert leaf in keys.ROBOT_LEAVES, leaf
    return [f"{keys.ROBOTS_PREFIX}/{rid}/{leaf}" for rid in robot_ids]


def _experiment_keys(experiment_ids: list[str], leaf: str) -> list[str]:
    assert leaf in keys.EXPERIMENT_LEAVES, leaf
    return [f"{keys.EXPERIMENTS_PREFIX}/{eid}/{leaf}" for eid in experiment_ids]


def access_control(policy: AccessPolicy) -> dict[str, Any]:
    """The router's ``access_control`` configuration (zenoh 1.x JSON) for ``policy``.

    Returns:
        A JSON-serializable mapping for ``Config.insert_json5("access_control", ...)``.
    """
    rids = policy.robot_ids
    everything = f"{keys.ZENOH_PREFIX}/**"
    rules = [
        # Observing: subscriptions, liveliness watches, queries (ingress) and what the router
        # delivers to the observer (egress). Publishing is granted per role below.
        _rule("observe-requests", ["ingress"],
              ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              [everything]),
        _rule("observe-queries", ["ingress"], ["query"], [
            f"{keys.EXPERIMENTS_PREFIX}/**",
            *(k for leaf in ROBOT_QUERYABLE_OWNERS if leaf not in ROBOT_QUERIERS
              for k in _robot_keys(rids, leaf)),
        ]),
        # Declarations reach other sessions too: a client's publisher sends only while the
        # router has declared it a matching subscriber (write-side filtering), so without
        # these every publisher goes quiet once its interest is answered.
        _rule("observe-deliveries", ["egress"],
              ["put", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"],
              [everything]),
    ]
    policies: list[dict[str, Any]] = [
        {"id": "observers", "rules": ["observe-requests", "observe-queries",
                                      "observe-deliveries"],
         "subjects": ["authenticated"]},
    ]
    grants: dict[str, list[str]] = {}

    def grant(user: str, rule: dict[str, Any]) -> None:
        rules.append(rule)
        grants.setdefault(user, []).append(rule["id"])

    for user in (LEARNER_USER, BRIDGE_USER, ROBOT_USER):
        puts = [k for leaf, who in ROBOT_LEAF_PUBLISHERS.items() if user in who
                for k in _robot_keys(rids, leaf)]
        if user == LEARNER_USER:
            puts += [k for leaf in EXPERIMENT_LEARNER_LEAVES
                     for k in _experiment_keys(["*"], leaf)]
        if user in ESTOP_PUBLISHERS:
            puts += _robot_keys(rids, keys.ESTOP_LEAF)
        grant(user, _rule(f"{user}-put", ["ingress"], ["put"], puts))
        tokens = [k for leaf, who in ROBOT_TOKEN_OWNERS.items() if who == user
                  for k in _robot_keys(rids, leaf)]
        if tokens:
            grant(user, _rule(f"{user}-tokens", ["ingress"], ["liveliness_token"], tokens))
        answers = [k for leaf, who in ROBOT_QUERYABLE_OWNERS.items() if who == user
                   for k in _robot_keys(rids, leaf)]
        if user == LEARNER_USER:
            answers += _experiment_keys(["*"], keys.EXPERIMENT_STATE_LEAF)
        if answers:
            grant(user, _rule(f"{user}-queryables", ["ingress"],
                              ["declare_queryable", "reply"], answers))
            grant(user, _rule(f"{user}-queries", ["egress"], ["query"], answers))
        asks = [k for leaf, who in ROBOT_QUERIERS.items() if user in who
                for k in _robot_keys(rids, leaf)]
        if asks:
            grant(user, _rule(f"{user}-asks", ["ingress"], ["query"], asks))

    for name, experiment_ids in sorted(policy.operators.items()):
        user = operator_user(name)
        puts = _robot_keys(rids, keys.ESTOP_LEAF)
        # its own preference/<name> key only: the service takes the operator from the key
        puts += [f"{k}/{name}" for k in
                 _experiment_keys(experiment_ids, keys.EXPERIMENT_PREFERENCE_LEAF)]
        grant(user, _rule(f"{user}-put", ["ingress"], ["put"], puts))

    subjects: list[dict[str, Any]] = [{"id": "authenticated"}]  # no property: every session
    for user, rule_ids in grants.items():
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": rule_ids, "subjects": [user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def read_users_file(path: Path) -> list[str]:
    """The user names of a router's user/password dictionary (one ``user:password`` a line).

    zenoh reads the same file (``transport/auth/usrpwd/dictionary_file``): the user is what
    precedes the first ``:``, both sides are trimmed, blank lines are skipped.

    Raises:
        InputError: the file cannot be read, or a line has no ``:``, an empty user or password.
    """
    from shared.errors import InputError

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError("users_file", f"{path}: {exc.strerror}",
                         "mount the user/password dictionary (a secret file) there") from None
    users: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user.strip() or not password.strip():
            raise InputError("users_file", f"{path} line {number} is not 'user:password'",
                             "write one user:password a line, both non-empty")
        users.append(user.strip())
    if not users:
        raise InputError("users_file", f"{path} lists no user",
                         "write one user:password a line (learner, bridge, robot, ...)")
    return users


def secure_router_config(
    cfg: zenoh.Config, *, users_file: Path, policy: AccessPolicy | None
) -> list[str]:
    """Make the router ``cfg`` authenticate every session and, with ``policy``, filter them.

    Args:
        cfg: the router's configuration (modified in place).
        users_file: its user/password dictionary (a secret file).
        policy: the access policy; ``None`` = authenticated sessions may do anything.

    Returns:
        The user names of ``users_file``.

    Raises:
        InputError: a bad ``users_file``.
    """
    users = read_users_file(users_file)
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file)))
    if policy is not None:
        cfg.insert_json5("access_control", json.dumps(access_control(policy)))
    return users
