"""Key expressions of the robot bridge (shared/keys.py)."""

from __future__ import annotations

import pytest

from shared import keys
from shared.errors import InputError


def test_robot_keys_are_under_the_robot_prefix() -> None:
    got = {leaf: keys.robot_key("amber-1", leaf) for leaf in keys.ROBOT_LEAVES}
    assert got[keys.GAIT_LEAF] == "gaitpref/robots/amber-1/gait"
    assert got[keys.ROBOT_TELEMETRY_LEAF] == "gaitpref/robots/amber-1/robot/telemetry"
    assert all(k.startswith("gaitpref/robots/amber-1/") for k in got.values())
    assert len(set(got.values())) == len(keys.ROBOT_LEAVES)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a b", "$x", "r#1"])
def test_robot_id_must_be_one_plain_chunk(bad: str) -> None:
    with pytest.raises(InputError, match="robot_id"):
        keys.robot_key(bad, keys.GAIT_LEAF)


def test_unknown_leaf_is_refused() -> None:
    with pytest.raises(InputError, match="leaf"):
        keys.robot_key("r1", "telemetry")
