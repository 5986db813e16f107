"""Settings of the experiment service (services/learner/experiment_settings.py): the nested
zenoh settings, from keywords and from the environment, validated at construction."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from services.learner.experiment_settings import ExperimentSettings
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
