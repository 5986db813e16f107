"""An experiment's record as an :class:`~shared.schemas.export.ExperimentExport`, and its two
file formats (``gaitpref experiment export ID --format json|npz``).

:func:`build_export` is pure (a record in, an export out; the posterior is the stored learner's,
rebuilt from its JSON state). :func:`export_columns` lays the entries out as arrays, one table
per kind, named ``<kind>.<field>`` (nested fields dotted: ``trial.summary.mcot``): numbers and
booleans as float arrays (missing = NaN), equal-length number lists as 2-D arrays, strings as
string arrays, anything else as one JSON string per entry. :func:`write_npz` stores those
columns, the posterior's arrays (``posterior.*``) and the whole export as JSON
(``export_json``), so a kind the columns cannot hold is still in the file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from shared.errors import InputError
from shared.schemas.experiment import ExperimentRecord, slot_index
from shared.schemas.export import (
    AStarEntry,
    AutomaticEntry,
    ExperimentExport,
    ExportEntry,
    GaitEntry,
    LabelEntry,
    PosteriorExport,
    PreferenceEntry,
    SuggestionEntry,
    TrialEntry,
    UndoExportEntry,
)

if TYPE_CHECKING:
    from services.optimizer_worker.cache import GaitCache
    from shared.schemas.gait import GaitResult

EXPORT_FORMATS = ("json", "npz")


def _posterior(record: ExperimentRecord) -> PosteriorExport | None:
    """The stored learner's posterior over the executed actions (None before any feedback)."""
    from services.learner.linecospar import LineCoSparNLP

    learner = LineCoSparNLP.from_state(record.learner_state)
    try:
        post = learner.posterior()
    except InputError:  # no feedback yet
        return None
    std = np.sqrt(np.clip(np.diag(post.cov), 0.0, None))
    return PosteriorExport(
        actions=post.actions.tolist(), mean=post.mean.tolist(), std=std.tolist(),
        best_index=int(post.best_index), lengthscales=post.lengthscales.tolist(),
        signal_variance=float(post.signal_variance),
    )


def gait_ids(record: ExperimentRecord) -> list[str]:
    """The distinct gait cache ids of the record's trials, in order of first use."""
    seen: dict[str, None] = {}
    for it in record.iterations:
        for t in it.trials:
            if t.gait_id is not None:
                seen.setdefault(t.gait_id, None)
    return list(seen)


def read_gaits(cache: GaitCache, ids: list[str]) -> dict[str, GaitResult]:
    """The cached gaits of ``ids`` (ids not in the cache, or not cache ids, are left out).

    Raises:
        redis.exceptions.ConnectionError: the cache's Redis is unreachable.
    """
    wanted = []
    for gid in ids:
        try:
            wanted.append((gid, cache.parse_id(gid)))
        except ValueError:
            continue
    found = cache.get_many([k for _, k in wanted])
    return {gid: g for (gid, _), g in zip(wanted, found, strict=True) if g is not None}


def _gait_entry(iteration: int, gait_id: str, g: GaitResult, t_unix_s: float | None
                ) -> GaitEntry:
    cert = g.certificate
    return GaitEntry(
        iteration=iteration, t_unix_s=t_unix_s, gait_id=gait_id, action=list(g.action),
        alpha=g.alpha, step_time_s=g.step_time_s, theta_plus=g.theta_plus,
        theta_minus=g.theta_minus, x0=list(g.x0), mcot=g.mcot, peak_torque_nm=g.peak_torque_nm,
        min_normal_force_n=g.min_normal_force_n, max_friction_ratio=g.max_friction_ratio,
        certified=None if cert is None else cert.certified, certificate=cert,
    )


def build_export(
    record: ExperimentRecord, *, now_unix_s: float,
    gaits: Mapping[str, GaitResult] | None = None,
) -> ExperimentExport:
    """Every action, gait, trial summary, answer and ``a*`` of ``record``, and its posterior.

    Entries are in the order they happened within each iteration: each gait of ``gaits`` (by
    gait cache id; :func:`read_gaits`) before its first trial, the trials, then the answer (or
    the automatic feedback), then ``a*``.
    """
    gaits = gaits or {}
    entries: list[ExportEntry] = []
    shown: set[str] = set()
    for it in record.iterations:
        for t in it.trials:
            gid = t.gait_id
            if gid is not None and gid in gaits and gid not in shown:
                shown.add(gid)
                entries.append(_gait_entry(it.iteration, gid, gaits[gid], t.solved_at_unix_s))
            entries.append(TrialEntry(
                iteration=it.iteration, t_unix_s=t.command_at_unix_s or t.solved_at_unix_s,
                slot=t.slot, action=t.action, gait_id=t.gait_id, status=t.status,
                solve_status=t.solve_status, solve_message=t.solve_message,
                certified=t.certified, certificate_failures=t.certificate_failures,
                mcot_planned=t.mcot_planned, presolved=t.presolved, trial_id=t.trial_id,
                not_run_reason=t.not_run_reason, summary=t.summary,
            ))
        for fb in record.feedback:
            if fb.iteration != it.iteration:
                continue
            if fb.kind == "label":
                assert fb.level is not None
                entries.append(LabelEntry(
                    iteration=fb.iteration, t_unix_s=fb.received_at_unix_s,
                    message_id=fb.message_id, operator=fb.operator, reason=fb.reason,
                    slot=fb.slot, action=fb.action, level=fb.level, undone_by=fb.undone_by))
            else:
                assert fb.dimension is not None and fb.direction is not None
                entries.append(SuggestionEntry(
                    iteration=fb.iteration, t_unix_s=fb.received_at_unix_s,
                    message_id=fb.message_id, operator=fb.operator, reason=fb.reason,
                    slot=fb.slot, action=fb.action, dimension=fb.dimension,
                    direction=fb.direction, neighbour=fb.neighbour, undone_by=fb.undone_by))
        pref = it.preference
        if pref is not None:
            actions = it.actions
            entries.append(PreferenceEntry(
                iteration=it.iteration,
                t_unix_s=it.preference_received_at_unix_s or it.told_at_unix_s,
                message_id=pref.message_id, operator=pref.operator, reason=pref.reason,
                no_preference=pref.no_preference, pairs=pref.pairs,
                winner_actions=[actions[slot_index(p.winner)] for p in pref.pairs],
                loser_actions=[actions[slot_index(p.loser)] for p in pref.pairs],
            ))
        elif it.told is not None:
            entries.append(AutomaticEntry(iteration=it.iteration, t_unix_s=it.told_at_unix_s,
                                          told=it.told))
        if it.a_star is not None:
            entries.append(AStarEntry(iteration=it.iteration, t_unix_s=it.told_at_unix_s,
                                      action=it.a_star, posterior_mean=it.a_star_mean))
    for u in record.undos:
        undone = u.undone_preference
        entries.append(UndoExportEntry(
            iteration=u.undone_iteration, t_unix_s=u.received_at_unix_s,
            message_id=u.message_id, operator=u.operator, reason=u.reason,
            undone_kind=u.undone_kind, undone_message_id=u.undone_message_id,
            undone_pairs=[] if undone is None else list(undone.pairs),
            undone_no_preference=None if undone is None else undone.no_preference,
            archived_iterations=u.archived_iterations,
        ))
    return ExperimentExport(
        experiment_id=record.experiment_id, status=record.status, config=record.config,
        iterations_done=record.iterations_done, exported_at_unix_s=now_unix_s,
        entries=entries, posterior=_posterior(record),
    )


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
    else:
        out[prefix] = value


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, str)


def _column(values: list[Any]) -> npt.NDArray[Any]:
    """One column of a kind's table (rules in the module docstring)."""
    present = [v for v in values if v is not None]
    if present and all(_is_number(v) for v in present):
        return np.array([math.nan if v is None else float(v) for v in values], dtype=float)
    if present and all(isinstance(v, str) for v in present):
        return np.array(["" if v is None else v for v in values], dtype=str)
    if present and all(isinstance(v, list) and all(_is_number(x) for x in v) for v in present):
        widths = {len(v) for v in present}
        if len(widths) == 1 and widths != {0}:
            (w,) = widths
            return np.array([[math.nan] * w if v is None else [float(x) for x in v]
                             for v in values], dtype=float)
    return np.array([json.dumps(v) for v in values], dtype=str)


def export_columns(export: ExperimentExport) -> dict[str, npt.NDArray[Any]]:
    """The entries as arrays, ``<kind>.<field>`` -> one row per entry of that kind."""
    rows: dict[str, list[dict[str, Any]]] = {}
    for entry in export.entries:
        flat: dict[str, Any] = {}
        _flatten(entry.kind, entry.model_dump(mode="json", exclude={"kind"}), flat)
        rows.setdefault(entry.kind, []).append(flat)
    columns: dict[str, npt.NDArray[Any]] = {}
    for kind_rows in rows.values():
        names = sorted({name for row in kind_rows for name in row})
        for name in names:
            columns[name] = _column([row.get(name) for row in kind_rows])
    return columns


def write_export(export: ExperimentExport, path: Path, *, fmt: str) -> None:
    """Write ``export`` to ``path`` as ``json`` or ``npz``.

    Raises:
        InputError: an unknown ``fmt``.
    """
    if fmt == "json":
        path.write_text(export.model_dump_json(indent=2) + "\n", encoding="utf-8")
    elif fmt == "npz":
        write_npz(export, path)
    else:
        raise InputError("--format", f"is {fmt!r}", f"pass one of {', '.join(EXPORT_FORMATS)}")


def write_npz(export: ExperimentExport, path: Path) -> None:
    """The columns, the posterior arrays and the whole export as JSON, in one ``.npz``."""
    arrays: dict[str, npt.NDArray[Any]] = dict(export_columns(export))
    post = export.posterior
    if post is not None:
        arrays["posterior.actions"] = np.array(post.actions, dtype=float)
        arrays["posterior.mean"] = np.array(post.mean, dtype=float)
        arrays["posterior.std"] = np.array(post.std, dtype=float)
        arrays["posterior.best_index"] = np.array(post.best_index)
        arrays["posterior.lengthscales"] = np.array(post.lengthscales, dtype=float)
        arrays["posterior.signal_variance"] = np.array(post.signal_variance)
    arrays["export_json"] = np.array(export.model_dump_json())
    with path.open("wb") as f:
        np.savez_compressed(f, **arrays)  # type: ignore[arg-type]
