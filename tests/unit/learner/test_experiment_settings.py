"""Settings of the experiment service (services/learner/experiment_settings.py): the nested
zenoh settings, from keywords and from the environment, validated at construction."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.learner.experiment_settings import ExperimentSettings
from shared.errors import InputError
from shared.zenoh_settings import ZenohSettings


def test_default_is_a_client_of_the_local_router() -> None:
    assert ExperimentSettings().zenoh == ZenohSettings.client()


def test_nested_environment_and_keywords(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__CONNECT", '["tcp/127.0.0.1:7480"]')
    assert ExperimentSettings().zenoh == ZenohSettings.client(["tcp/127.0.0.1:7480"])
    s = ExperimentSettings(zenoh={"connect": ["tcp/127.0.0.1:7481"]})
    assert (s.zenoh.mode, s.zenoh.connect) == ("client", ["tcp/127.0.0.1:7481"])


def test_the_flat_zenoh_fields_are_gone() -> None:
    with pytest.raises(ValidationError):
        ExperimentSettings(connect=["tcp/127.0.0.1:7447"])


def test_invalid_zenoh_settings_fail_at_construction(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__CONNECT", "[]")
    with pytest.raises(ValidationError, match="never meet"):
        ExperimentSettings()


def test_deployed_profile_refuses_a_passwordless_experiment_store() -> None:
    broker = {"url": "redis://redis:6379/0", "username": "learner", "password": "b"}
    deployed = {"profile": "deployed", "redis": broker}
    with pytest.raises(InputError, match="GAITPREF_EXPERIMENT_REDIS__PASSWORD") as info:
        ExperimentSettings(redis={"url": "redis://redis:6379/2"}, optimizer=deployed).check_safe()
    assert info.value.field == "redis.url"
    with pytest.raises(InputError, match="url"):  # the optimizer's broker is checked too
        ExperimentSettings(redis={"url": "redis://redis:6379/2", "password": "r"},
                           optimizer={"profile": "deployed"}).check_safe()
    ExperimentSettings(redis={"url": "redis://redis:6379/2", "username": "learner",
                              "password": "r"}, optimizer=deployed).check_safe()
    ExperimentSettings(redis={"url": "redis://redis:6379/2"}).check_safe()  # dev: allowed
