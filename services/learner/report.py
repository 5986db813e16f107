"""The report of one experiment: the paper's plots as PNGs and an ``index.html`` that shows them.

Paper: Tucker et al., "Preference-Based Learning for User-Guided HZD Gait Generation on Bipedal
Walking Robots", ICRA 2021: Fig. 3 (the posterior mean and standard deviation of the utility
over the executed actions, projected on pairs of action dimensions) and Fig. 4 (phase portraits
of the joints for gaits of increasing preference). :func:`write_report` draws, from an
:class:`~shared.schemas.experiment.ExperimentRecord` and the recorded telemetry of its trials
(:mod:`services.learner.telemetry_recorder`):

* ``posterior_mean.png``, ``posterior_std.png``: for each pair of action dimensions, every grid
  cell on which an executed action projects, coloured by the posterior mean (resp. standard
  deviation) of the learner's final posterior (``LineCoSparNLP.posterior()``); several actions
  on one cell: the one with the highest mean; ``a*`` starred;
* ``phase_portraits.png``: ``(q, dq/dt)`` of the hips and knees of the worst, middle and best
  recorded gait, ranked by that posterior mean;
* ``a_star.png``: ``a*`` per iteration (each dimension in its unit) and its posterior utility
  (as stored at each iteration, and under the final posterior with +-2 sigma);
* ``mcot_velocity.png``: each trial's measured mean forward velocity (against the commanded
  one) and mechanical cost of transport (against the planned one) per iteration;
* ``feasibility.png``: every executed action over pairs of dimensions by outcome (walked, fell,
  solve failed, not run).

The core does no I/O but writing the files it is asked to: the CLI
(:mod:`services.learner.report_commands`) and the demo read the store and call it. Matplotlib
runs on its Agg canvas (``matplotlib.figure.Figure`` + ``FigureCanvasAgg``, no pyplot state);
figures are 100 dpi with flat colours (each PNG well under 150 kB).
"""

from __future__ import annotations

import datetime
import html
import itertools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shared.action_space import ActionSpace
from shared.errors import InputError
from shared.robot_model import JOINT_NAMES
from shared.schemas.experiment import ExperimentRecord, TrialRecord
from shared.schemas.gait import TIMEOUT_STATUSES

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from services.learner.linecospar import LineCoSparNLP
    from services.learner.telemetry_recorder import RecordedTelemetry

FloatArray = npt.NDArray[np.float64]

DPI = 100
#: Short axis labels of the paper's action dimensions (others: ``name [unit]``).
_SHORT = {
    "velocity_mps": "velocity",
    "clearance_tau": "clearance phase τc",
    "min_clearance_m": "min. clearance",
    "impact_velocity_mps": "impact velocity",
    "step_length_m": "step length",
}
_NO_DATA: dict[str, Any] = dict(ha="center", va="center", fontsize=11, color="0.35", wrap=True)
_EMPTY_CELL = "0.93"
#: Outcome classes of a trial, their marker style and legend label (feasibility map).
_OUTCOMES: dict[str, dict[str, Any]] = {
    "walked": dict(marker="o", color="#2a9d4b", label="walked"),
    "fell": dict(marker="v", color="#e07b00", label="fell / aborted"),
    "solve_failed": dict(marker="X", color="#c0262d", label="solve failed / uncertified"),
    "solve_timed_out": dict(marker="P", color="#7b52ab", label="solve timed out (no evidence)"),
    "not_run": dict(marker="s", color="0.55", label="not run (refused, no answer)"),
}


@dataclass(frozen=True)
class ReportFigure:
    """One picture of the report."""

    file: str
    title: str
    caption: str


@dataclass(frozen=True)
class ReportFiles:
    """What :func:`write_report` wrote."""

    directory: Path
    index: Path
    figures: tuple[ReportFigure, ...]

    @property
    def paths(self) -> list[Path]:
        return [self.directory / f.file for f in self.figures]


#: The report's pictures, in the order of ``index.html``.
FIGURE_FILES = ("posterior_mean.png", "posterior_std.png", "phase_portraits.png", "a_star.png",
                "mcot_velocity.png", "feasibility.png")


def axis_label(space: ActionSpace, dim: int) -> str:
    """``"velocity [m/s]"``: the short name of dimension ``dim`` with its unit."""
    p = space.parameters[dim]
    return f"{_SHORT.get(p.name, p.name)} [{p.unit}]"


_TIMED_OUT_MESSAGE = re.compile(r"^(pre-solve |solve )?timed out:")


def trial_outcome(t: TrialRecord) -> str:
    """``walked``, ``fell``, ``solve_failed``, ``solve_timed_out`` (for lack of time: IPOPT's
    wall-time limit, Celery's time limit, the batch's wait; no evidence against the action),
    ``not_run`` (the keys of the feasibility map) or ``pending`` (still solving or running)."""
    if t.solve_status == "failed":
        status = t.solve_message.split(":", 1)[0]
        if status in TIMEOUT_STATUSES or _TIMED_OUT_MESSAGE.match(t.solve_message):
            return "solve_timed_out"
        return "solve_failed"
    if t.summary is not None:
        return "walked" if t.summary.walked else "fell"
    return "not_run" if t.not_run_reason else "pending"


# ---- the learner's view ------------------------------------------------------------------------


@dataclass(frozen=True)
class _Posterior:
    """The final posterior over the executed actions (None fields: no feedback yet)."""

    learner: LineCoSparNLP | None
    actions: FloatArray  # (n, dim)
    mean: FloatArray  # (n,)
    std: FloatArray  # (n,)
    best_index: int | None
    problem: str  # why there is none ("" when there is)
    best_rule: str = ""  # how the learner picks a* (for the notes)


def _best_rule_text(learner: LineCoSparNLP) -> str:
    """How ``learner`` picks ``a*``, in words (``LearnerConfig.best_rule``)."""
    cfg = learner.config
    text = {"mean": "argmax of μ", "lcb": f"argmax of μ − {cfg.best_lcb_beta:g}σ",
            "probable": "most often best in posterior draws"}.get(cfg.best_rule, cfg.best_rule)
    switch = float(getattr(cfg, "best_switch_z", 0.0) or 0.0)
    if switch > 0:
        text += f", moved only when better by more than {switch:g}σ"
    return text


def _posterior(record: ExperimentRecord, space: ActionSpace | None) -> tuple[_Posterior,
                                                                                ActionSpace]:
    from services.learner.linecospar import LineCoSparNLP

    try:
        learner = LineCoSparNLP.from_state(record.learner_state)
    except InputError as exc:
        sp = space or ActionSpace.paper_default()
        return _Posterior(None, np.zeros((0, sp.dim)), np.zeros(0), np.zeros(0), None,
                          f"the learner state is unreadable ({exc})"), sp
    sp = space or learner.space
    try:
        post = learner.posterior()
    except InputError:
        return _Posterior(learner, np.zeros((0, sp.dim)), np.zeros(0), np.zeros(0), None,
                          "no feedback told to the learner yet"), sp
    std = np.sqrt(np.clip(np.diag(post.cov), 0.0, None))
    return _Posterior(learner, post.actions, post.mean, std, post.best_index, "",
                      _best_rule_text(learner)), sp


# ---- drawing helpers ---------------------------------------------------------------------------


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    """Render on the Agg canvas and write a 256-colour PNG (a third of the RGBA size)."""
    from PIL import Image

    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    image = Image.fromarray(np.ascontiguousarray(rgb)).quantize(
        colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    image.save(path, format="PNG", optimize=True)


def _note(fig: Figure, text: str) -> None:
    """A small grey note under the panels (laid out with them)."""
    fig.supxlabel(text, fontsize=8, color="0.35")


def _say(ax: Axes, text: str) -> None:
    """A panel without data says so."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, **_NO_DATA)
    ax.set_xticks([])
    ax.set_yticks([])


def _pairs(space: ActionSpace) -> list[tuple[int, int]]:
    return list(itertools.combinations(range(space.dim), 2))


def _grid_layout(n: int) -> tuple[int, int]:
    cols = min(n, 5)
    return (n + cols - 1) // cols, cols


def _edges(values: FloatArray) -> FloatArray:
    """Cell edges around sorted grid values (half a spacing either side)."""
    if values.size == 1:
        return np.array([values[0] - 0.5, values[0] + 0.5])
    mid = 0.5 * (values[1:] + values[:-1])
    return np.concatenate([[2 * values[0] - mid[0]], mid, [2 * values[-1] - mid[-1]]])


def _projected_cells(space: ActionSpace, i: int, j: int, actions: FloatArray,
                     value: FloatArray, rank: FloatArray) -> FloatArray:
    """``(len(grid_j), len(grid_i))`` the ``value`` of the action with the highest ``rank``
    among those projecting on each cell of dimensions ``(i, j)`` (nan: none)."""
    gi, gj = space.parameters[i].grid_values, space.parameters[j].grid_values
    cells = np.full((gj.size, gi.size), np.nan)
    best = np.full((gj.size, gi.size), -np.inf)
    ki = np.clip(np.round((actions[:, i] - gi[0]) / space.parameters[i].discretization), 0,
                 gi.size - 1).astype(int)
    kj = np.clip(np.round((actions[:, j] - gj[0]) / space.parameters[j].discretization), 0,
                 gj.size - 1).astype(int)
    for a, b, v, r in zip(ki, kj, value, rank, strict=True):
        if r > best[b, a]:
            best[b, a], cells[b, a] = r, v
    return cells


# ---- Fig. 3: the posterior over the executed actions -------------------------------------------


def _posterior_figure(post: _Posterior, space: ActionSpace, *, std: bool) -> Figure:
    pairs = _pairs(space)
    rows, cols = _grid_layout(len(pairs))
    fig = _figure(3.0 * cols + 1.0, 2.7 * rows + 0.6)
    axes = fig.subplots(rows, cols, squeeze=False)
    what = "Posterior standard deviation σ" if std else "Posterior mean μ"
    fig.suptitle(f"{what} of the utility over the {post.actions.shape[0]} executed actions, "
                 "projected on pairs of dimensions (★ a*)", fontsize=12)
    if post.problem:
        for ax in axes.flat:
            ax.set_visible(False)
        ax0 = fig.add_subplot(111)
        _say(ax0, f"No posterior to show: {post.problem}.")
        return fig
    values = post.std if std else post.mean
    lo, hi = float(np.min(values)), float(np.max(values))
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    cmap = "magma" if std else "viridis"
    mesh = None
    for ax, (i, j) in zip(axes.flat, pairs, strict=False):
        cells = _projected_cells(space, i, j, post.actions, values, post.mean)
        gi, gj = space.parameters[i].grid_values, space.parameters[j].grid_values
        ax.set_facecolor(_EMPTY_CELL)
        mesh = ax.pcolormesh(_edges(gi), _edges(gj), np.ma.masked_invalid(cells), cmap=cmap,
                             vmin=lo, vmax=hi, edgecolors="white", linewidth=0.3)
        if post.best_index is not None:
            a = post.actions[post.best_index]
            ax.plot(a[i], a[j], marker="*", ms=14, color="white", mec="black", mew=0.9)
        ax.set_xlabel(axis_label(space, i), fontsize=9)
        ax.set_ylabel(axis_label(space, j), fontsize=9)
        ax.tick_params(labelsize=8)
    for ax in list(axes.flat)[len(pairs):]:
        ax.set_visible(False)
    assert mesh is not None
    cbar = fig.colorbar(mesh, ax=axes, shrink=0.85, pad=0.01)
    cbar.set_label(("σ" if std else "μ") + " [utility, -]", fontsize=10)
    _note(fig, f"★ a*: the learner's best ({post.best_rule}); grey: no executed action "
          "projects there; several on one cell: the one with the highest mean")
    return fig


# ---- Fig. 4: phase portraits from the recorded telemetry ---------------------------------------


@dataclass(frozen=True)
class _RankedGait:
    iteration: int
    trial: TrialRecord
    mean: float
    telemetry: RecordedTelemetry


def _ranked_gaits(record: ExperimentRecord, telemetry: Mapping[str, RecordedTelemetry],
                  post: _Posterior) -> list[_RankedGait]:
    """Trials with recorded telemetry, worst to best by the final posterior mean of their
    action (by mean forward velocity when there is no posterior)."""
    found: list[tuple[int, TrialRecord, RecordedTelemetry]] = []
    for it in record.iterations:
        for t in it.trials:
            rec = telemetry.get(t.trial_id or "")
            if rec is not None and rec.n >= 2:
                found.append((it.iteration, t, rec))
    if not found:
        return []
    if post.learner is not None and not post.problem:
        means, _ = post.learner.predict(np.array([t.action for _, t, _ in found]))
    else:
        means = np.array([t.summary.mean_forward_velocity_mps if t.summary else -np.inf
                          for _, t, _ in found])
    order = np.argsort(means, kind="stable")
    return [_RankedGait(found[k][0], found[k][1], float(means[k]), found[k][2]) for k in order]


def _pick_three(ranked: list[_RankedGait]) -> list[tuple[str, _RankedGait | None]]:
    n = len(ranked)
    if n == 0:
        return [("worst", None), ("middle", None), ("best", None)]
    picks = {"worst": 0, "middle": n // 2, "best": n - 1}
    used: set[int] = set()
    out: list[tuple[str, _RankedGait | None]] = []
    for name in ("best", "middle", "worst"):  # the best first, so it survives n < 3
        k = picks[name]
        out.append((name, None if k in used else ranked[k]))
        used.add(k)
    return out[::-1]


def _open_at_impacts(rec: RecordedTelemetry, joint: int) -> tuple[FloatArray, FloatArray]:
    """``q`` and ``v`` of ``joint`` with a gap (nan) before every frame after an impact."""
    from shared.schemas.bridge import EVENT_STEP

    q, v = rec.q[:, joint], rec.v[:, joint]
    cut = np.flatnonzero(rec.events[1:] & EVENT_STEP) + 1
    return np.insert(q, cut, np.nan), np.insert(v, cut, np.nan)


def _phase_figure(record: ExperimentRecord, telemetry: Mapping[str, RecordedTelemetry],
                  post: _Posterior) -> Figure:
    ranked = _ranked_gaits(record, telemetry, post)
    picks = _pick_three(ranked)
    joints = (("hip", JOINT_NAMES.index("left_hip"), JOINT_NAMES.index("right_hip")),
              ("knee", JOINT_NAMES.index("left_knee"), JOINT_NAMES.index("right_knee")))
    fig = _figure(13.0, 7.4)
    axes = fig.subplots(2, 3, squeeze=False)
    ranked_by = "posterior mean μ" if post.learner is not None and not post.problem else \
        "mean forward velocity"
    fig.suptitle(f"Phase portraits of the recorded gaits: worst, middle and best of "
                 f"{len(ranked)} by {ranked_by}" if ranked else
                 "Phase portraits of the recorded gaits: no gait recorded yet", fontsize=12)
    for col, (name, gait) in enumerate(picks):
        for row, (joint, left, right) in enumerate(joints):
            ax = axes[row, col]
            if gait is None:
                _say(ax, "no recorded telemetry" if not ranked else
                     f"fewer than three recorded gaits:\nno separate {name} gait")
                if row == 0:
                    ax.set_title(name, fontsize=11)
                continue
            rec = gait.telemetry
            for idx, side, color, ls in ((left, "left", "#1f77b4", "-"),
                                         (right, "right", "#d62728", "--")):
                ax.plot(*_open_at_impacts(rec, idx), color=color, lw=1.0, alpha=0.85, ls=ls,
                        label=f"{side} {joint}")
                ax.plot(rec.q[0, idx], rec.v[0, idx], "o", color=color, ms=4)
            ax.set_xlabel(f"{joint} angle q [rad]", fontsize=9)
            ax.set_ylabel(f"{joint} velocity q̇ [rad/s]", fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="best", frameon=False)
            if row == 0:
                t = gait.trial
                s = t.summary
                how = (f"{s.steps_taken} steps, {s.mean_forward_velocity_mps:.2f} m/s"
                       + ("" if s.walked else f", {s.outcome}")) if s else t.status
                ax.set_title(f"{name}: iteration {gait.iteration} gait {t.slot}, "
                             f"μ={gait.mean:.2f}\n{how}; {rec.n} frames, "
                             f"{rec.t_s[-1] - rec.t_s[0]:.1f} s", fontsize=10)
    _note(fig, "telemetry recorded at ≤ 100 Hz; a dot marks each trial's first frame; the "
          "velocity jumps at impacts are left open")
    return fig


# ---- a* per iteration --------------------------------------------------------------------------


def _a_star_figure(record: ExperimentRecord, post: _Posterior, space: ActionSpace) -> Figure:
    its = [it for it in record.iterations if it.a_star is not None]
    fig = _figure(9.0, 1.55 * (space.dim + 1) + 0.9)
    axes = fig.subplots(space.dim + 1, 1, sharex=True, squeeze=False)[:, 0]
    fig.suptitle("a* (the best executed action) and its posterior utility per iteration",
                 fontsize=12)
    if not its:
        for ax in axes:
            ax.set_visible(False)
        _say(fig.add_subplot(111), "No iteration told yet: no a* to show.")
        return fig
    x = np.array([it.iteration for it in its])
    a = np.array([it.a_star for it in its], dtype=float)
    ax = axes[0]
    stored = np.array([np.nan if it.a_star_mean is None else it.a_star_mean for it in its])
    ax.plot(x, stored, "o-", color="#1f77b4", ms=4, label="μ(a*) when told")
    if post.learner is not None and not post.problem:
        mu, cov = post.learner.predict(a)
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        ax.plot(x, mu, "s--", color="#ff7f0e", ms=4, label="μ(a*) final posterior")
        ax.fill_between(x, mu - 2 * sd, mu + 2 * sd, color="#ff7f0e", alpha=0.18,
                        label="final ±2σ")
    ax.set_ylabel("utility [-]", fontsize=9)
    ax.legend(fontsize=8, ncol=3, loc="best", frameon=False)
    ax.grid(alpha=0.3)
    for d in range(space.dim):
        ax = axes[d + 1]
        p = space.parameters[d]
        ax.step(x, a[:, d], where="post", color="0.2", lw=1.2)
        ax.plot(x, a[:, d], "o", color="#2a9d4b", ms=4)
        pad = 0.06 * (p.upper - p.lower or 1.0)
        ax.set_ylim(p.lower - pad, p.upper + pad)
        ax.set_ylabel(axis_label(space, d).replace(" [", "\n["), fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[-1].set_xlabel("iteration" + (f"  (a*: {post.best_rule})" if post.best_rule else ""),
                        fontsize=10)
    axes[-1].xaxis.get_major_locator().set_params(integer=True)
    return fig


# ---- MCOT and velocity per iteration -----------------------------------------------------------


def _trials_figure(record: ExperimentRecord, space: ActionSpace) -> Figure:
    fig = _figure(10.0, 6.4)
    ax_v, ax_m = fig.subplots(2, 1, sharex=True)
    fig.suptitle("Trials per iteration: mean forward velocity and mechanical cost of transport",
                 fontsize=12)
    rows = [(it.iteration, k, t) for it in record.iterations for k, t in enumerate(it.trials)]
    n_per = max((len(it.trials) for it in record.iterations), default=1)
    width = 0.6 / max(n_per - 1, 1)
    vel = [(it + (k - (n_per - 1) / 2) * width, t) for it, k, t in rows]
    has_v = has_m = False
    vi = space.names.index("velocity_mps") if "velocity_mps" in space.names else None
    for x, t in vel:
        s = t.summary
        if vi is not None:
            ax_v.plot(x, t.action[vi], "o", mfc="none", mec="0.45", ms=7)
        if s is not None:
            has_v = True
            ax_v.plot(x, s.mean_forward_velocity_mps, "o" if s.walked else "v",
                      color="#1f77b4" if s.walked else "#e07b00", ms=6)
            if s.mcot is not None:
                has_m = True
                ax_m.plot(x, s.mcot, "o" if s.walked else "v",
                          color="#1f77b4" if s.walked else "#e07b00", ms=6)
        if t.mcot_planned is not None:
            has_m = True
            ax_m.plot(x, t.mcot_planned, "D", mfc="none", mec="0.45", ms=6)
        kind = trial_outcome(t)
        if kind in ("solve_failed", "solve_timed_out", "not_run"):
            style = _OUTCOMES[kind]
            for ax in (ax_v, ax_m):
                ax.axvline(x, color=style["color"], alpha=0.6, lw=1.0, ls=":")
            if vi is not None:
                ax_v.plot(x, t.action[vi], ls="", marker=style["marker"], color=style["color"],
                          ms=7)
    from matplotlib.lines import Line2D

    legend = [Line2D([], [], ls="", marker="o", color="#1f77b4", label="measured (walked)"),
              Line2D([], [], ls="", marker="v", color="#e07b00", label="measured (fell)"),
              *(Line2D([], [], ls=":", marker=_OUTCOMES[k]["marker"],
                       color=_OUTCOMES[k]["color"], label=_OUTCOMES[k]["label"])
                for k in ("solve_failed", "solve_timed_out", "not_run"))]
    fig.legend(handles=[Line2D([], [], ls="", marker="o", mfc="none", mec="0.45",
                               label="velocity commanded (action)"),
                        Line2D([], [], ls="", marker="D", mfc="none", mec="0.45",
                               label="MCOT planned (gait NLP)"), *legend],
               fontsize=9, ncol=3, loc="outside lower center", frameon=False)
    ax_v.set_ylabel("mean forward velocity [m/s]", fontsize=10)
    ax_m.set_ylabel("MCOT [-]", fontsize=10)
    ax_m.set_xlabel("iteration (gaits A, B, ... side by side)", fontsize=10)
    iterations = sorted({it.iteration for it in record.iterations})
    if len(iterations) <= 30:
        ax_m.set_xticks(iterations)
    else:
        ax_m.xaxis.get_major_locator().set_params(integer=True)
    for ax, has, what in ((ax_v, has_v, "a velocity"), (ax_m, has_m, "an MCOT")):
        ax.grid(alpha=0.3)
        if not has:
            ax.text(0.5, 0.5, f"no trial summary with {what} yet", transform=ax.transAxes,
                    **_NO_DATA)
    if not rows:
        ax_m.set_xticks([])
    return fig


# ---- the feasibility map of failed actions -----------------------------------------------------


def _feasibility_figure(record: ExperimentRecord, space: ActionSpace) -> Figure:
    trials = [t for it in record.iterations for t in it.trials if trial_outcome(t) != "pending"]
    by_kind: dict[str, list[list[float]]] = {k: [] for k in _OUTCOMES}
    for t in trials:
        by_kind[trial_outcome(t)].append(t.action)
    n_failed = sum(len(v) for k, v in by_kind.items() if k != "walked")
    pairs = _pairs(space)
    rows, cols = _grid_layout(len(pairs))
    fig = _figure(3.0 * cols + 0.4, 2.7 * rows + 1.0)
    axes = fig.subplots(rows, cols, squeeze=False)
    fig.suptitle(f"Feasibility of the executed actions: {n_failed} of {len(trials)} gaits did "
                 "not walk (solve failures, time-outs, falls, not run), over pairs of "
                 "dimensions", fontsize=12)
    if not trials:
        for ax in axes.flat:
            ax.set_visible(False)
        _say(fig.add_subplot(111), "No trial finished yet: no action to place.")
        return fig
    # a small fixed offset per outcome keeps projections of different outcomes on one grid
    # point apart (a point alone stays on the grid)
    offsets = {"walked": (0.0, 0.0), "fell": (0.2, 0.2), "solve_failed": (-0.2, 0.2),
               "solve_timed_out": (-0.2, -0.2), "not_run": (0.2, -0.2)}
    grid = space.discretization
    for ax, (i, j) in zip(axes.flat, pairs, strict=False):
        pi, pj = space.parameters[i], space.parameters[j]
        cells = {kind: {tuple(np.round(np.asarray(a)[[i, j]] / grid[[i, j]]).astype(int))
                        for a in acts} for kind, acts in by_kind.items()}
        for kind, style in _OUTCOMES.items():
            pts = np.array(by_kind[kind], dtype=float).reshape(-1, space.dim)
            if not pts.size:
                continue
            others = set().union(*(c for k, c in cells.items() if k != kind))
            shared = np.array([tuple(np.round(p[[i, j]] / grid[[i, j]]).astype(int)) in others
                               for p in pts])
            dx, dy = offsets[kind]
            ax.scatter(pts[:, i] + shared * dx * pi.discretization,
                       pts[:, j] + shared * dy * pj.discretization,
                       marker=style["marker"], c=style["color"], alpha=0.85,
                       s=60 if style["marker"] in ("P", "X") else 36,
                       edgecolors="none" if style["marker"] in ("P", "X") else "white",
                       linewidths=0.4,
                       label=f"{style['label']} ({len(pts)})")
        ax.set_xlim(pi.lower - 0.5 * pi.discretization, pi.upper + 0.5 * pi.discretization)
        ax.set_ylim(pj.lower - 0.5 * pj.discretization, pj.upper + 0.5 * pj.discretization)
        ax.set_xlabel(axis_label(space, i), fontsize=9)
        ax.set_ylabel(axis_label(space, j), fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(pairs):]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9,
               frameon=False)
    return fig


# ---- the report --------------------------------------------------------------------------------


def _summary_rows(record: ExperimentRecord, post: _Posterior, space: ActionSpace,
                  n_telemetry: int) -> list[tuple[str, str]]:
    trials = [t for it in record.iterations for t in it.trials]
    counts = {k: sum(1 for t in trials if trial_outcome(t) == k) for k in (*_OUTCOMES,
                                                                          "pending")}
    labels = {**{k: v["label"] for k, v in _OUTCOMES.items()}, "pending": "still pending"}
    updated = datetime.datetime.fromtimestamp(record.updated_at_unix_s, datetime.UTC)
    rows = [
        ("experiment", record.experiment_id),
        ("status", f"{record.status}, {record.iterations_done} iterations told (record "
                   f"revision {record.revision}, updated {updated:%Y-%m-%d %H:%M:%S} UTC)"),
        ("trials", ", ".join(f"{counts[k]} {labels[k]}" for k in labels
                             if counts[k] or k != "pending")),
        ("recorded telemetry", f"{n_telemetry} trials"),
    ]
    hist = record.a_star_history
    if hist:
        rows.append(("a*", ", ".join(
            f"{_SHORT.get(n, n)} {v:g}" + ("" if p.unit in ("-", "") else f" {p.unit}")
            for n, v, p in zip(space.names, hist[-1], space.parameters, strict=True))))
    if not post.problem and post.best_index is not None:
        rows.append(("μ(a*), σ(a*)", f"{post.mean[post.best_index]:.3f}, "
                     f"{post.std[post.best_index]:.3f}"))
    return rows


def _figures(record: ExperimentRecord, n_telemetry: int) -> tuple[ReportFigure, ...]:
    return (
        ReportFigure("posterior_mean.png", "Posterior mean over the executed actions (Fig. 3)",
                     "Each panel projects the executed actions on two action dimensions; a "
                     "cell's colour is the learner's posterior mean utility there (the best of "
                     "the actions that project on it). The star is a*."),
        ReportFigure("posterior_std.png", "Posterior standard deviation (Fig. 3)",
                     "The posterior standard deviation of the same actions: low where the "
                     "operator's answers pinned the utility down."),
        ReportFigure("phase_portraits.png", "Phase portraits (Fig. 4)",
                     f"Joint angle against joint velocity of both hips and knees, from the "
                     f"telemetry recorded during the trials ({n_telemetry} recorded), for the "
                     "worst, middle and best gait by posterior mean."),
        ReportFigure("a_star.png", "a* per iteration",
                     "The best executed action after each iteration, dimension by dimension "
                     "(y range = the action space's bounds), and its posterior utility."),
        ReportFigure("mcot_velocity.png", "Velocity and MCOT per iteration",
                     "Measured by the bridge from each trial's telemetry (filled) against what "
                     "was commanded or planned (hollow)."),
        ReportFigure("feasibility.png", "Feasibility map of the executed actions",
                     "Every executed action by outcome: the failed ones (solve failures and "
                     "uncertified gaits, falls, gaits not run) against those that walked; a "
                     "solve that ran out of time is shown apart (no evidence against its "
                     "action). Points of different outcomes on one grid point are offset by a "
                     "fifth of a grid step."),
    )


def _iteration_rows(record: ExperimentRecord) -> list[list[str]]:
    """One row per iteration: its gaits and how each ended, the answer, a*."""
    out: list[list[str]] = []
    for it in record.iterations:
        gaits = []
        for t in it.trials:
            s = t.summary
            how = (f"{s.steps_taken} steps, {s.mean_forward_velocity_mps:.2f} m/s"
                   + (f", MCOT {s.mcot:.2f}" if s.mcot is not None else "")
                   + ("" if s.walked else f", {s.outcome}")) if s else t.status.replace("_", " ")
            gaits.append(f"{t.slot}: {how}")
        if it.preference is not None:
            answer = ("no preference" if it.preference.no_preference else
                      ", ".join(f"{p.winner} ≻ {p.loser}" for p in it.preference.pairs))
        elif it.told is not None and it.told.automatic:
            answer = "automatic (fewer than two gaits walked)"
        else:
            answer = it.phase.replace("_", " ")
        a_star = "" if it.a_star is None else "[" + ", ".join(f"{v:g}" for v in it.a_star) + "]"
        out.append([str(it.iteration), "; ".join(gaits), answer, a_star])
    return out


def _index_html(record: ExperimentRecord, figures: Sequence[ReportFigure],
                rows: list[tuple[str, str]]) -> str:
    e = html.escape
    table = "\n".join(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in rows)
    iterations = "\n".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>"
                           for r in _iteration_rows(record))
    body = "\n".join(
        f'<section><h2>{e(f.title)}</h2><p>{e(f.caption)}</p>'
        f'<a href="{e(f.file)}"><img src="{e(f.file)}" alt="{e(f.title)}"></a></section>'
        for f in figures)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>gaitpref report: {e(record.experiment_id)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1320px;
       color: #222; padding: 0 1em; }}
table {{ border-collapse: collapse; margin-bottom: 1.5em; }}
th, td {{ text-align: left; padding: 0.25em 1em 0.25em 0; vertical-align: top; }}
th {{ color: #555; font-weight: 600; }}
section {{ margin: 2em 0; }}
img {{ max-width: 100%; border: 1px solid #ddd; }}
p {{ max-width: 60em; color: #444; }}
table.its td, table.its th {{ border-top: 1px solid #e4e4e4; font-size: 0.92em; }}
</style></head>
<body>
<h1>Experiment {e(record.experiment_id)}</h1>
<table>
{table}
</table>
{body}
<section><h2>Iterations</h2>
<table class="its"><tr><th>iteration</th><th>gaits</th><th>answer</th><th>a* after it</th></tr>
{iterations}
</table></section>
</body></html>
"""


def draw_figures(
    record: ExperimentRecord,
    *,
    telemetry: Mapping[str, RecordedTelemetry] | None = None,
    space: ActionSpace | None = None,
) -> dict[str, Figure]:
    """The report's figures (file name -> an Agg :class:`Figure`), drawn, not written.

    Args: as :func:`write_report`.
    """
    tel = dict(telemetry or {})
    post, sp = _posterior(record, space)
    return {
        "posterior_mean.png": _posterior_figure(post, sp, std=False),
        "posterior_std.png": _posterior_figure(post, sp, std=True),
        "phase_portraits.png": _phase_figure(record, tel, post),
        "a_star.png": _a_star_figure(record, post, sp),
        "mcot_velocity.png": _trials_figure(record, sp),
        "feasibility.png": _feasibility_figure(record, sp),
    }


def write_report(
    record: ExperimentRecord,
    out_dir: Path,
    *,
    telemetry: Mapping[str, RecordedTelemetry] | None = None,
    space: ActionSpace | None = None,
) -> ReportFiles:
    """Draw the report of ``record`` into ``out_dir`` (created; existing files replaced).

    Args:
        record: the stored experiment.
        out_dir: the report's directory.
        telemetry: recorded telemetry, trial id -> recording
            (:func:`services.learner.telemetry_recorder.load_recorded`); None = none.
        space: the action space (None: the learner state's).

    Returns:
        The files written: :data:`FIGURE_FILES` and ``index.html``.
    """
    tel = dict(telemetry or {})
    drawn = draw_figures(record, telemetry=tel, space=space)
    post, sp = _posterior(record, space)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = _figures(record, len(tel))
    for f in figures:
        _save(drawn[f.file], out_dir / f.file)
    index = out_dir / "index.html"
    index.write_text(_index_html(record, figures, _summary_rows(record, post, sp, len(tel))),
                     encoding="utf-8")
    return ReportFiles(directory=out_dir, index=index, figures=figures)
