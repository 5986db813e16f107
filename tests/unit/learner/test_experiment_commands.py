"""``gaitpref prefer`` / ``experiment`` argument handling through the project's CLI boundary
(bad arguments are refused before any network traffic, with the option and the fix)."""

from __future__ import annotations

import json
from typing import Any

import pytest

from services.local.cli import main
from shared.cli import ExitStatus


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--winner", "none", "--loser", "A"], "--loser"),
        (["--winner", "AB"], "--winner"),
        (["--winner", "7"], "--winner"),
        (["--winner", "A", "--loser", "A"], "--loser"),
        (["--winner", "A", "--loser", "b2"], "--loser"),
    ],
)
def test_prefer_refuses_bad_arguments(
    args: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["prefer", "--experiment", "e1", "--iteration", "0", *args])
    assert code == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert f"{field}:" in err and "Fix:" in err


def test_prefer_refuses_an_operator_other_than_the_authenticated_one(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__MODE", "client")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__USERNAME", "operator-alice")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__PASSWORD", "x")
    code = main(["prefer", "--experiment", "e1", "--iteration", "0", "--winner", "A",
                 "--loser", "B", "--operator", "bob"])
    assert code == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "--operator:" in err and "operator-alice" in err


def test_experiment_schemas_lists_keys_and_schemas(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "schemas"]) == ExitStatus.OK
    out = json.loads(capsys.readouterr().out)
    assert out["key_expressions"]["preference"] == "gaitpref/experiments/<experiment_id>/preference"
    pref = out["schemas"]["Preference"]
    assert {"experiment_id", "iteration"} <= set(pref["required"])
    assert pref["properties"]["schema_name"]["const"] == "gaitpref.preference"


def test_experiment_show_prints_the_stored_record(
    redis_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    import redis

    from services.learner.experiment import make_learner
    from services.learner.experiment_store import ExperimentStore
    from shared.action_space import ActionSpace
    from shared.schemas.experiment import ExperimentConfig, ExperimentRecord

    store = ExperimentStore(redis.Redis.from_url(redis_server))
    cfg = ExperimentConfig()
    learner = make_learner(cfg, ActionSpace.paper_default())
    store.delete("cli-show")
    store.save(ExperimentRecord(experiment_id="cli-show", config=cfg, created_at_unix_s=0.0,
                                updated_at_unix_s=0.0, learner_state=learner.state_dict()))
    assert main(["experiment", "show", "--id", "cli-show", "--redis", redis_server]) == 0
    assert "experiment cli-show (running, revision 1): 0 iterations told" in (
        capsys.readouterr().out)
    assert main(["experiment", "show", "--id", "cli-show", "--redis", redis_server,
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["learner_state"] == learner.state_dict()
    assert main(["experiment", "show", "--id", "nope", "--redis", redis_server]) == 2
    assert "--id:" in capsys.readouterr().err


def _store_two(redis_server: str) -> None:
    import redis

    from services.learner.experiment_store import ExperimentStore
    from tests.unit.learner.test_export import make_record

    store = ExperimentStore(redis.Redis.from_url(redis_server))
    for eid in ("cli-list-a", "cli-list-b"):
        store.delete(eid)
        store.save(make_record().model_copy(update={"experiment_id": eid}))


def test_experiment_list_and_status_show_each_experiment(
    redis_server: str, capsys: pytest.CaptureFixture[str]
) -> None:
    _store_two(redis_server)
    assert main(["experiment", "list", "--redis", redis_server]) == ExitStatus.OK
    out = capsys.readouterr().out
    for eid in ("cli-list-a", "cli-list-b"):
        assert f"{eid}: finished, 2/2 iterations told, iteration 1 told, a* [" in out
    assert main(["experiment", "status", "cli-list-b", "--redis", redis_server]) == 0
    out = capsys.readouterr().out
    assert "cli-list-b: finished" in out and "cli-list-a" not in out
    assert "operators alice" in out and "last answer: iteration 0: B>A by alice" in out
    assert main(["experiment", "status", "--redis", redis_server, "--json"]) == 0
    got = {s["experiment_id"]: s for s in json.loads(capsys.readouterr().out)}
    assert {"cli-list-a", "cli-list-b"} <= set(got)
    assert got["cli-list-a"]["operators"] == ["alice"]
    assert got["cli-list-a"]["iterations_done"] == 2
    assert main(["experiment", "status", "nope", "--redis", redis_server]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "EXPERIMENT_IDS:" in err and "gaitpref experiment list" in err


def test_experiment_export_writes_json_and_npz(
    redis_server: str, tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    import numpy as np

    from shared.schemas.export import ExperimentExport

    _store_two(redis_server)
    out = tmp_path / "a.json"
    assert main(["experiment", "export", "cli-list-a", "--redis", redis_server,
                 "--cache-redis", redis_server, "--out", str(out)]) == ExitStatus.OK
    got = capsys.readouterr()
    assert "4 trial, 1 preference, 2 a_star, 1 automatic" in got.out
    assert "4 of 4 gaits are not in the gait cache" in got.err
    exp = ExperimentExport.model_validate_json(out.read_text())
    assert exp.experiment_id == "cli-list-a" and exp.posterior is not None
    npz = tmp_path / "a.npz"
    assert main(["experiment", "export", "cli-list-a", "--format", "npz", "--redis",
                 redis_server, "--no-gaits", "--out", str(npz)]) == ExitStatus.OK
    with np.load(npz) as z:
        assert z["trial.action"].shape == (4, 5)
    assert main(["experiment", "export", "cli-list-a", "--format", "csv", "--redis",
                 redis_server, "--no-gaits"]) == ExitStatus.USAGE
    assert "--format:" in capsys.readouterr().err
    assert main(["experiment", "export", "cli-list-a", "--format", "npz", "--out", "-",
                 "--redis", redis_server]) == ExitStatus.USAGE
    assert "--out:" in capsys.readouterr().err


def test_operate_refuses_a_bad_experiment_id_or_operator(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    assert main(["operate", "--experiment", "bad id"]) == ExitStatus.USAGE
    assert "--experiment:" in capsys.readouterr().err
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__MODE", "client")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__USERNAME", "operator-alice")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__PASSWORD", "x")
    assert main(["operate", "--experiment", "e1", "--operator", "bob"]) == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "--operator:" in err and "operator-alice" in err


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["suggest", "--iteration", "0", "--slot", "A", "--dimension", "velocity_mps",
          "--direction", "2"], "--direction"),
        (["suggest", "--iteration", "0", "--slot", "AB", "--dimension", "velocity_mps",
          "--direction", "-1"], "--slot"),
        (["label", "--iteration", "0", "--slot", "7", "--level", "3"], "--slot"),
    ],
)
def test_label_and_suggest_refuse_bad_arguments(
    args: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main([args[0], "--experiment", "e1", *args[1:]])
    assert code == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert f"{field}:" in err and "Fix:" in err


def test_undo_refuses_an_operator_other_than_the_authenticated_one(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__MODE", "client")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__USERNAME", "operator-alice")
    monkeypatch.setenv("GAITPREF_EXPERIMENT_ZENOH__PASSWORD", "x")
    code = main(["undo", "--experiment", "e1", "--operator", "bob"])
    assert code == ExitStatus.USAGE
    err = capsys.readouterr().err
    assert "--operator:" in err and "operator-alice" in err
