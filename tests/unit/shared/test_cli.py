"""The one CLI error boundary (shared/cli.py): statuses, one-line messages, settings errors."""

from __future__ import annotations

from typing import Annotated

import pytest
import typer
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.cli import (
    ExitStatus,
    build_settings,
    exit_commands,
    exit_service,
    given,
    run_app,
    run_guarded,
)
from shared.errors import GaitprefError, InputError, ServiceUnavailableError, WorkFailedError
from shared.zenoh_settings import ZenohSettings, service_defaults

CLIENT = ZenohSettings.client()


class _Settings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="GAITPREF_CLITEST_", env_nested_delimiter="__", extra="forbid"
    )

    timeout_s: Annotated[float, Field(gt=0)] = 1.0
    zenoh: Annotated[ZenohSettings, service_defaults(CLIENT)] = CLIENT


def test_exit_statuses_are_unique_and_documented() -> None:
    assert [s.value for s in ExitStatus] == [0, 1, 2, 3, 4, 130]
    assert ExitStatus.USAGE == 2  # click's own status for usage errors


def _raising(exc: BaseException) -> ExitStatus:
    def body() -> None:
        raise exc

    return run_guarded(body)


@pytest.mark.parametrize(
    ("exc", "status", "printed"),
    [
        (InputError("--x", "is 3", "pass 2"), ExitStatus.USAGE, "error: --x: is 3. Fix: pass 2"),
        (WorkFailedError("solve did not converge"), ExitStatus.FAILED, "failed: solve did not"),
        (ServiceUnavailableError("redis down"), ExitStatus.UNAVAILABLE, "unavailable: redis"),
        (GaitprefError("broken"), ExitStatus.ERROR, "error: broken"),
        (KeyboardInterrupt(), ExitStatus.INTERRUPTED, ""),
        (typer.Exit(4), ExitStatus.UNAVAILABLE, ""),
    ],
)
def test_errors_map_to_one_status_and_one_line(
    exc: BaseException, status: ExitStatus, printed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _raising(exc) is status
    err = capsys.readouterr().err
    assert printed in err and "Traceback" not in err
    assert len(err.strip().splitlines()) <= 1


def test_an_unclassified_error_keeps_its_traceback() -> None:
    with pytest.raises(ZeroDivisionError):
        _raising(ZeroDivisionError("bug"))


def test_settings_error_names_the_field_the_env_var_and_the_fix(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("GAITPREF_CLITEST_TIMEOUT_S", "-1")
    with pytest.raises(InputError) as info:
        build_settings(_Settings)
    assert info.value.field == "_Settings.timeout_s"
    assert "GAITPREF_CLITEST_TIMEOUT_S" in info.value.fix
    monkeypatch.delenv("GAITPREF_CLITEST_TIMEOUT_S")
    with pytest.raises(InputError) as info:
        build_settings(_Settings, {"zenoh": {"connect": []}})
    assert info.value.field == "_Settings.zenoh" and "never meet" in info.value.problem
    assert "GAITPREF_CLITEST_ZENOH__*" in info.value.fix
    monkeypatch.setenv("GAITPREF_CLITEST_ZENOH__CONNECT", "not json")
    with pytest.raises(InputError, match="valid JSON"):
        build_settings(_Settings)
    monkeypatch.setenv("GAITPREF_CLITEST_ZENOH__CONNECT", '["tcp/127.0.0.1:7470"]')
    assert build_settings(_Settings).zenoh.connect == ["tcp/127.0.0.1:7470"]


def _app() -> typer.Typer:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @app.command("count")
    def count(n: Annotated[int, typer.Option("--n")] = 1) -> None:
        build_settings(_Settings, {"timeout_s": n})
        typer.echo(f"n={n}")

    @app.command("other")
    def other() -> None:
        """A second command, so ``count`` is a subcommand."""

    return app


def test_run_app_usage_errors_print_usage_and_exit_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert run_app(_app(), ["count", "--n", "2"]) is ExitStatus.OK
    assert capsys.readouterr().out == "n=2\n"
    for argv in (["count", "--bogus"], ["count", "--n", "abc"], ["nope"]):
        assert run_app(_app(), argv) is ExitStatus.USAGE
        err = capsys.readouterr().err
        assert "Usage:" in err and "Traceback" not in err
    assert run_app(_app(), ["count", "--n", "0"]) is ExitStatus.USAGE
    assert "GAITPREF_CLITEST_TIMEOUT_S" in capsys.readouterr().err


def test_given_keeps_only_the_options_given_nested_groups_included() -> None:
    assert given(a=None, b=[], c=0, d=False, e=["x"]) == {"c": 0, "d": False, "e": ["x"]}
    assert given(zenoh={"listen": None, "connect": []}) == {}
    assert given(zenoh={"listen": None, "connect": ["tcp/127.0.0.1:1"]}) == {
        "zenoh": {"connect": ["tcp/127.0.0.1:1"]}
    }
    overrides = given(timeout_s=2.0, zenoh={"connect": ["tcp/127.0.0.1:1"]})
    assert build_settings(_Settings, overrides).zenoh.connect == ["tcp/127.0.0.1:1"]


def test_exit_commands_runs_one_registered_command_as_a_subcommand(
    capsys: pytest.CaptureFixture[str],
) -> None:
    def register(app: typer.Typer) -> None:
        @app.command("hello")
        def hello() -> None:
            raise WorkFailedError("nope")

    with pytest.raises(SystemExit) as exit_info:
        exit_commands(register, ["hello"], help="test app")
    assert exit_info.value.code == ExitStatus.FAILED
    assert "failed: nope" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        exit_commands(register, ["--help"], help="test app")
    assert exit_info.value.code == ExitStatus.OK
    assert "test app" in capsys.readouterr().out


def test_exit_service_refuses_invalid_environment_settings_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    ran: list[object] = []
    monkeypatch.setenv("GAITPREF_CLITEST_TIMEOUT_S", "-1")
    with pytest.raises(SystemExit) as exit_info:
        exit_service(_Settings, lambda *, settings: ran.append(settings))
    assert exit_info.value.code == ExitStatus.USAGE
    assert "GAITPREF_CLITEST_TIMEOUT_S" in capsys.readouterr().err
    assert ran == []
    monkeypatch.setenv("GAITPREF_CLITEST_TIMEOUT_S", "3")
    with pytest.raises(SystemExit) as exit_info:
        exit_service(_Settings, lambda *, settings: ran.append(settings))
    assert exit_info.value.code == ExitStatus.OK
    assert [s.timeout_s for s in ran] == [3.0]  # type: ignore[attr-defined]
