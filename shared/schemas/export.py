"""The export of one experiment (``gaitpref experiment export ID --format json|npz``).

An :class:`ExperimentExport` is the stored :class:`~shared.schemas.experiment.ExperimentRecord`
laid out for analysis: a time-ordered list of *entries*, each tagged by its ``kind``, and the
learner's posterior over the executed actions. Kinds today:

* ``gait`` -- a solved gait, once, before its first trial (from the gait cache, when the export
  reads it): the Bezier gait (alpha, phase range, x0, step time), the NLP's figures and the
  whole certificate;
* ``trial`` -- one gait of one iteration: its action, solve, certificate verdict and trial
  summary (walked, steps, velocity, MCOT, tracking error, impact speed);
* ``preference`` -- an accepted operator answer (pairs or no preference), who and when;
* ``automatic`` -- an iteration told without an answer (fewer than two gaits walked);
* ``a_star`` -- the best executed action after an iteration and its posterior mean.

The entry list is a discriminated union on ``kind``: a new kind of feedback (an ordinal label,
an undo, a coactive suggestion) is one more model added to :data:`ExportEntry`, and both formats
carry it without other change (the npz writer tabulates every kind by its fields).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.schemas.bridge import TrialSummary
from shared.schemas.experiment import (
    Action,
    ExperimentConfig,
    PreferencePair,
    SlotLabel,
    SlotStatus,
    ToldFeedback,
)
from shared.schemas.gait import GaitCertificate

EXPORT_SCHEMA_NAME = "gaitpref.experiment_export"


class _Entry(BaseModel):
    model_config = ConfigDict(extra="forbid")

    iteration: int
    #: When it happened [s since the epoch] (None: the record has no time for it).
    t_unix_s: float | None = None


class TrialEntry(_Entry):
    """One gait of one iteration: its action, its solve and certificate, its trial."""

    kind: Literal["trial"] = "trial"
    slot: SlotLabel
    action: Action
    gait_id: str | None
    status: SlotStatus
    solve_status: str
    solve_message: str = ""
    certified: bool | None
    certificate_failures: list[str] = Field(default_factory=list)
    mcot_planned: float | None = None
    presolved: bool = False
    trial_id: str | None = None
    not_run_reason: str = ""
    summary: TrialSummary | None = None


class GaitEntry(_Entry):
    """A solved gait (``iteration``: its first trial's), from the gait cache."""

    kind: Literal["gait"] = "gait"
    gait_id: str
    action: Action
    #: ``(4, 6)`` Bezier coefficients of the actuated outputs [rad].
    alpha: list[list[float]]
    step_time_s: float
    theta_plus: float
    theta_minus: float
    #: ``(14,)`` the post-impact state ``(q, v)``.
    x0: list[float]
    mcot: float
    peak_torque_nm: float
    min_normal_force_n: float
    max_friction_ratio: float
    certified: bool | None
    certificate: GaitCertificate | None = None


class PreferenceEntry(_Entry):
    """An accepted operator answer."""

    kind: Literal["preference"] = "preference"
    message_id: str
    operator: str = ""
    reason: str = ""
    no_preference: bool
    pairs: list[PreferencePair] = Field(default_factory=list)
    #: The winners' and losers' actions, in the order of ``pairs``.
    winner_actions: list[Action] = Field(default_factory=list)
    loser_actions: list[Action] = Field(default_factory=list)


class AutomaticEntry(_Entry):
    """An iteration told without an operator answer (what the learner was told)."""

    kind: Literal["automatic"] = "automatic"
    told: ToldFeedback


class AStarEntry(_Entry):
    """``a*`` after an iteration."""

    kind: Literal["a_star"] = "a_star"
    action: Action
    posterior_mean: float | None = None


class LabelEntry(_Entry):
    """An operator's ordinal rating (1 bad .. 5 good) of a walked gait."""

    kind: Literal["label"] = "label"
    message_id: str
    operator: str = ""
    reason: str = ""
    slot: SlotLabel
    action: Action
    level: int
    #: The undo that took it back (None: in force).
    undone_by: str | None = None


class SuggestionEntry(_Entry):
    """A coactive suggestion: the neighbour one grid step along ``dimension`` preferred to
    the walked gait's ``action``."""

    kind: Literal["suggestion"] = "suggestion"
    message_id: str
    operator: str = ""
    reason: str = ""
    slot: SlotLabel
    action: Action
    dimension: str
    direction: int
    neighbour: Action | None = None
    undone_by: str | None = None


class UndoExportEntry(_Entry):
    """An applied undo (``iteration``: the undone entry's): who, when, what it took back and
    the iterations it archived."""

    kind: Literal["undo"] = "undo"
    message_id: str
    operator: str = ""
    reason: str = ""
    undone_kind: str
    undone_message_id: str
    #: The undone preference's pairs (a label or suggestion: its own entry, ``undone_by``).
    undone_pairs: list[PreferencePair] = Field(default_factory=list)
    undone_no_preference: bool | None = None
    archived_iterations: list[int] = Field(default_factory=list)


ExportEntry = Annotated[
    GaitEntry | TrialEntry | PreferenceEntry | AutomaticEntry | AStarEntry | LabelEntry
    | SuggestionEntry | UndoExportEntry,
    Field(discriminator="kind"),
]
ENTRY_KINDS: tuple[str, ...] = ("gait", "trial", "preference", "automatic", "a_star", "label",
                                "suggestion", "undo")


class PosteriorExport(BaseModel):
    """The learner's Laplace posterior over the executed actions (after the last feedback)."""

    model_config = ConfigDict(extra="forbid")

    #: ``(n, dim)`` executed actions [raw units, project order].
    actions: list[list[float]]
    #: ``(n,)`` posterior mean utility and its standard deviation.
    mean: list[float]
    std: list[float]
    #: Index of ``a*`` in ``actions``.
    best_index: int
    #: ``(dim,)`` kernel lengthscales [raw units] and ``sigma_f^2``.
    lengthscales: list[float]
    signal_variance: float


class ExperimentExport(BaseModel):
    """Everything of one experiment for analysis (module docstring)."""

    model_config = ConfigDict(extra="forbid")

    schema_name: Literal["gaitpref.experiment_export"] = "gaitpref.experiment_export"
    schema_version: Literal[1] = 1
    experiment_id: str
    status: str
    config: ExperimentConfig
    iterations_done: int
    exported_at_unix_s: float
    entries: list[ExportEntry]
    #: None before the first feedback.
    posterior: PosteriorExport | None = None

    def of_kind(self, kind: str) -> list[Any]:
        """The entries of one ``kind``, in order."""
        return [e for e in self.entries if e.kind == kind]
