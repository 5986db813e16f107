"""The router's access control: every key has its publisher role, operators their experiments."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from shared import keys
from shared.errors import InputError
from shared.zenoh_acl import (
    ESTOP_PUBLISHERS,
    ROBOT_LEAF_PUBLISHERS,
    ROBOT_QUERYABLE_OWNERS,
    ROBOT_TOKEN_OWNERS,
    AccessPolicy,
    access_control,
    operator_user,
)


def _allowed(acl: dict, user: str, flow: str, message: str) -> set[str]:
    """Key expressions ``user`` is allowed ``message`` on in ``flow`` (its own policy only)."""
    rules = {r["id"]: r for r in acl["rules"]}
    out: set[str] = set()
    for pol in acl["policies"]:
        if user not in pol["subjects"]:
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if flow in r["flows"] and message in r["messages"]:
                out |= set(r["key_exprs"])
    return out


def test_every_robot_leaf_has_exactly_one_kind_of_owner() -> None:
    # A new leaf in shared/keys.py must be given to a role here, or nobody may publish it.
    owned = [*ROBOT_LEAF_PUBLISHERS, *ROBOT_TOKEN_OWNERS, *ROBOT_QUERYABLE_OWNERS,
             keys.ESTOP_LEAF]
    assert sorted(owned) == sorted(keys.ROBOT_LEAVES)
    assert ESTOP_PUBLISHERS == ("learner",)


def test_roles_publish_only_their_keys() -> None:
    acl = access_control(AccessPolicy(robot_ids=["amber-1"],
                                      operators={"alice": ["exp-a", "exp-b"]}))
    robot = "gaitpref/robots/amber-1"
    assert _allowed(acl, "learner", "ingress", "put") == {
        f"{robot}/gait", f"{robot}/control", f"{robot}/estop",
        "gaitpref/experiments/*/state", "gaitpref/experiments/*/ack",
        "gaitpref/experiments/*/errors",
    }
    assert _allowed(acl, "robot", "ingress", "put") == {
        f"{robot}/robot/telemetry", f"{robot}/robot/status", f"{robot}/errors",
    }
    assert _allowed(acl, "bridge", "ingress", "put") == {
        f"{robot}/trial/state", f"{robot}/trial/summary", f"{robot}/errors",
        f"{robot}/robot/gait", f"{robot}/robot/control", f"{robot}/robot/heartbeat",
    }
    assert _allowed(acl, "operator-alice", "ingress", "put") == {
        f"{robot}/estop", "gaitpref/experiments/exp-a/preference/alice",
        "gaitpref/experiments/exp-b/preference/alice",
    }
    assert _allowed(acl, "robot", "ingress", "liveliness_token") == {f"{robot}/alive/robot"}
    assert _allowed(acl, "bridge", "ingress", "liveliness_token") == {f"{robot}/alive/bridge"}
    assert _allowed(acl, "robot", "ingress", "declare_queryable") == {f"{robot}/robot/info"}
    assert _allowed(acl, "robot", "egress", "query") == {f"{robot}/robot/info"}
    # trial/query: answered by the bridge, asked by the learner only
    assert _allowed(acl, "bridge", "ingress", "declare_queryable") == {f"{robot}/trial/query"}
    assert _allowed(acl, "bridge", "egress", "query") == {f"{robot}/trial/query"}
    assert _allowed(acl, "learner", "ingress", "query") == {f"{robot}/trial/query"}
    for user in ("robot", "bridge", "operator-alice"):
        assert _allowed(acl, user, "ingress", "query") == set()
    assert _allowed(acl, "learner", "ingress", "declare_queryable") == {
        "gaitpref/experiments/*/state"}
    # Nobody is granted deletes, and everything not granted is denied.
    assert acl["default_permission"] == "deny"
    assert not any("delete" in r["messages"] for r in acl["rules"])


def test_every_authenticated_session_may_observe() -> None:
    acl = access_control(AccessPolicy())
    assert {"id": "authenticated"} in acl["subjects"]
    for message in ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"):
        assert _allowed(acl, "authenticated", "ingress", message) == {"gaitpref/**"}
    # queries: the experiments and the robot's info, not the learner's trial/query
    assert _allowed(acl, "authenticated", "ingress", "query") == {
        "gaitpref/experiments/**", "gaitpref/robots/*/robot/info"}
    for message in ("put", "reply", "liveliness_token", "declare_subscriber",
                    "declare_queryable"):
        assert _allowed(acl, "authenticated", "egress", message) == {"gaitpref/**"}
    assert _allowed(acl, "authenticated", "ingress", "put") == set()


def test_ids_are_unique_and_every_reference_resolves() -> None:
    acl = access_control(AccessPolicy(operators={"alice": ["e1"], "bob": ["e2"]}))
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids)
    assert len(set(subject_ids)) == len(subject_ids)
    for pol in acl["policies"]:
        assert set(pol["rules"]) <= set(rule_ids)
        assert set(pol["subjects"]) <= set(subject_ids)
    assert {"id": "operator-bob", "usernames": ["operator-bob"]} in acl["subjects"]


def test_zenoh_accepts_the_configuration() -> None:
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("access_control",
                     json.dumps(access_control(AccessPolicy(operators={"alice": ["e1"]}))))


def test_bad_names_are_refused() -> None:
    with pytest.raises(ValidationError, match="plain name"):
        AccessPolicy(operators={"al:ice": ["e1"]})
    with pytest.raises(ValidationError, match="plain name"):
        AccessPolicy(operators={"alice": ["e/1"]})
    with pytest.raises(ValidationError, match="plain name"):
        AccessPolicy(robot_ids=["**"])
    with pytest.raises(InputError, match="operator"):
        operator_user("bob smith")
    assert operator_user("bob") == "operator-bob"
