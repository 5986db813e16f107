"""Learning benchmark for LineCoSparNLP: a simulated operator with a hidden utility.

The operator answers each pairwise comparison with probit noise,
``P(a > b) = Phi((U(a) - U(b)) / (sqrt(2) sigma_op))``, ``U`` normalized to [0, 1] over the grid.
Utility families (on the action space of the paper, Table I):

* ``bump``: one smooth Gaussian bump at a uniformly random optimum, widths >= 0.3 of each range;
* ``two_peak``: a mixture of two such bumps (second peak 0.5-0.9 of the first);
* ``gp_paper``: GP samples with the paper's lengthscales (raw units; random Fourier features).

Metrics per iteration, averaged over seeds: normalized utility of ``a*`` (qEUBO-style) and mean
normalized utility of the batch's actions (CoSpar-style); how often ``a*`` changes and how often
it is worse than two iterations before; the wall time (and CPU time) of ask()+tell().

Scenarios: ``--fail-rate`` makes proposed gaits fail at random (independently of the utility),
told as ``--fail-as`` (``fell``: ``failed=``, the gait loses; ``solve_failed``: no comparison,
feasibility map; ``timed_out``: no comparison); ``--tie-band`` makes the operator answer "no
preference" when the perceived difference is within the band.

Seeds: ``--seed-set report`` (the default) is the held-out set 1000-1009 of the README's
figures, never tuned on; ``--seed-set tune`` is 0-19, the seeds every default was tuned on.
Seed ``s`` draws the utility, the learner's seed and the operator's noise.

``--botorch`` adds BoTorch's PairwiseGP + qEUBO (:mod:`benchmarks.botorch_peer`) as a peer on the
same seeds, families, noise and failures, one comparison per iteration; it needs the ``bench``
extra (a CPU build of torch first) and is imported only then.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/learning_bench.py [--quick] [--ablation]
[--botorch]``. Writes PNG plots to ``benchmarks/out/`` and prints the tables.

Ordinal labels and coactive suggestions, at equal operator effort, with this bench's families,
seeds and operator: :mod:`benchmarks.feedback_bench`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.learner.config import PAPER_LENGTHSCALES, LearnerConfig
from services.learner.linecospar import LineCoSparNLP
from shared.action_space import ActionSpace

FloatArray = npt.NDArray[np.float64]
OUT = Path(__file__).resolve().parent / "out"


@dataclass(frozen=True)
class Utility:
    """A hidden utility, normalized to [0, 1] over the grid."""

    family: str
    fn: Callable[[FloatArray], FloatArray]
    lo: float
    hi: float

    def __call__(self, X: FloatArray) -> FloatArray:
        return (self.fn(np.atleast_2d(X)) - self.lo) / (self.hi - self.lo)


def _bump(space: ActionSpace, rng: np.random.Generator) -> Callable[[FloatArray], FloatArray]:
    c = rng.random(space.dim)
    w = rng.uniform(0.3, 0.6, space.dim)
    return lambda X: np.exp(-0.5 * np.sum(((space.normalized(X) - c) / w) ** 2, axis=1))


def make_utility(family: str, space: ActionSpace, rng: np.random.Generator) -> Utility:
    if family == "bump":
        fn = _bump(space, rng)
    elif family == "two_peak":
        f1, f2 = _bump(space, rng), _bump(space, rng)
        h = rng.uniform(0.5, 0.9)
        fn = lambda X: f1(X) + h * f2(X)  # noqa: E731
    elif family == "gp_paper":
        n_feat = 2000
        ls = np.array([PAPER_LENGTHSCALES[n] for n in space.names])
        om = rng.standard_normal((n_feat, space.dim)) / ls
        b = rng.uniform(0, 2 * np.pi, n_feat)
        wts = rng.standard_normal(n_feat) * np.sqrt(2.0 / n_feat)
        fn = lambda X: np.cos(X @ om.T + b) @ wts  # noqa: E731
    else:
        raise ValueError(family)
    g = fn(space.grid())
    return Utility(family, fn, float(g.min()), float(g.max()))


#: The default before issue 14 (Thompson self-sparring over 5 lines, a* follows the mean).
PREVIOUS_DEFAULT = LearnerConfig(
    name="previous_default", batch_rule="self_sparring", n_lines=5, best_switch_z=0.0
)


def method_configs(space: ActionSpace, ablation: bool) -> dict[str, LearnerConfig]:
    paper = LearnerConfig.paper(space)
    out = {
        "default": LearnerConfig(),
        "previous_default": PREVIOUS_DEFAULT,
        "paper": paper,
        "linecospar_lag2": LearnerConfig.paper(space, line_anchor_lag=2, name="linecospar_lag2"),
        "random": LearnerConfig(acquisition="random", name="random"),
    }
    if ablation:
        # the chain from the paper to the previous default, one change at a time ...
        d = PREVIOUS_DEFAULT
        fit = d.model_copy(
            update={"name": "A:paper+fit", "line_kind": "paper", "snap_to_grid": False,
                    "n_lines": 1, "thompson_temperature": 1.0}
        )
        iso = fit.model_copy(
            update={"name": "B:A+iso_lines", "line_kind": "isotropic", "snap_to_grid": True}
        )
        multi = iso.model_copy(update={"name": "C:B+5_lines", "n_lines": 5})
        # (C + thompson_temperature 0.2 = the previous default) ... then to the default
        eubo = d.model_copy(update={"name": "D:prev+eubo", "batch_rule": "eubo"})
        more = eubo.model_copy(update={"name": "E:D+10_lines", "n_lines": 10})
        # (E + best_switch_z = the default)
        # ... and alternatives measured but not adopted
        n = LearnerConfig()
        alts = [
            d.model_copy(update={"name": "alt:lcb_best", "best_rule": "lcb"}),
            d.model_copy(update={"name": "alt:probable", "best_rule": "probable"}),
            d.model_copy(update={"name": "alt:incumbent", "batch_rule": "incumbent"}),
            d.model_copy(update={"name": "alt:grad_line", "gradient_line": True}),
            d.model_copy(update={"name": "alt:50_random", "n_random_candidates": 50}),
            n.model_copy(update={"name": "alt:paper_ls_prior", "lengthscale_prior": "paper"}),
            n.model_copy(update={"name": "alt:ties_split", "tie_weight": 1.0}),
            n.model_copy(update={"name": "alt:ties_davidson", "tie_weight": 1.0,
                                 "tie_model": "davidson"}),
        ]
        out.update({c.name: c for c in (fit, iso, multi, eubo, more, *alts)})
    return out


@dataclass(frozen=True)
class Scenario:
    """The simulated operator and robot.

    Attributes:
        sigma_op: probit operator noise [normalized utility].
        fail_rate: probability that a proposed gait fails, independently of its utility.
        fail_as: how a failure is told: ``"fell"`` (``failed=``: it loses to the walking gait),
            ``"solve_failed"`` (``solve_failed=``: no comparison, feasibility map) or
            ``"timed_out"`` (``timed_out=``: nothing recorded against the action).
        tie_band: the operator says "no preference" when the perceived difference
            ``U(a) - U(b) + noise`` is within +-``tie_band`` (0 = never).
    """

    sigma_op: float = 0.05
    fail_rate: float = 0.0
    fail_as: str = "solve_failed"
    tie_band: float = 0.0


@dataclass
class Run:
    """One learning run: per-iteration arrays of length ``iters``."""

    best_u: FloatArray  # normalized utility of a*
    samp_u: FloatArray  # mean normalized utility of the batch
    times: FloatArray  # ask + tell wall time [s]
    changed: FloatArray  # a* differs from the previous iteration's
    worse2: FloatArray  # U(a*_i) < U(a*_{i-2}) (nan for i < 2)
    ties: float = 0.0  # fraction of answers that were "no preference"
    cpu: FloatArray | None = None  # ask + tell CPU time of this process [s] (load-independent)


def _stability(best_actions: list[FloatArray], best_u: FloatArray) -> tuple[FloatArray, FloatArray]:
    iters = best_u.size
    changed = np.full(iters, np.nan)
    worse2 = np.full(iters, np.nan)
    for i in range(1, iters):
        changed[i] = float(not np.array_equal(best_actions[i], best_actions[i - 1]))
        if i >= 2:
            worse2[i] = float(best_u[i] < best_u[i - 2] - 1e-12)
    return changed, worse2


def _answer(
    u: FloatArray, op_rng: np.random.Generator, sc: Scenario, walking: list[int],
    coin_flips: bool,
) -> tuple[list[tuple[int, int]], list[tuple[int, int]] | None]:
    """The operator's answer on the walking gaits: ``(prefs, ties)``. Of more than two, the
    operator names the best (perceived utility ``U + N(0, sigma^2)`` each, the same noise on a
    difference as for two): it wins over each of the others."""
    if len(walking) < 2:
        return [], []
    if len(walking) > 2:
        p = u[walking] + sc.sigma_op * op_rng.standard_normal(len(walking))
        if coin_flips:
            p = op_rng.random(len(walking))
        order = np.argsort(-p)
        if p[order[0]] - p[order[1]] < sc.tie_band:
            return [], [(walking[i], walking[j]) for i in range(len(walking))
                        for j in range(i + 1, len(walking))]
        w = walking[int(order[0])]
        return [(w, k) for k in walking if k != w], None
    a, b = walking[0], walking[1]
    # probit operator: perceived difference d = U(a) - U(b) + N(0, 2 sigma^2)
    d = 0.0 if coin_flips else float(u[a] - u[b])
    d += np.sqrt(2.0) * sc.sigma_op * float(op_rng.standard_normal())
    if coin_flips:
        d = float(op_rng.random() - 0.5)
    if abs(d) < sc.tie_band:
        return [], [(a, b)]
    return ([(a, b)] if d > 0 else [(b, a)]), None


def run_one(
    space: ActionSpace,
    cfg: LearnerConfig,
    util: Utility,
    seed: int,
    iters: int,
    sigma_op: float | Scenario,
    *,
    coin_flips: bool = False,
    n_per_iteration: int = 2,
) -> Run:
    """One learning run; ``coin_flips`` makes the operator answer at random (timing);
    ``n_per_iteration`` gaits per batch (the operator names the best of them)."""
    sc = sigma_op if isinstance(sigma_op, Scenario) else Scenario(sigma_op=float(sigma_op))
    learner = LineCoSparNLP(space, n_per_iteration=n_per_iteration, random_seed=seed,
                            config=cfg)
    def tell(batch: list[FloatArray], prefs: list[tuple[int, int]],
             ties: list[tuple[int, int]] | None, fails: list[int]) -> None:
        kw: dict[str, object] = {}
        if fails:
            key = {"fell": "failed", "solve_failed": "solve_failed", "timed_out": "timed_out"}
            kw[key[sc.fail_as]] = fails
            if ties is None and not prefs:
                ties = []
        learner.tell(prefs, ties=ties, **kw)

    return drive(learner.ask, tell, learner.best, util, seed, iters, sc, coin_flips=coin_flips)


def drive(
    ask: Callable[[], list[FloatArray]],
    tell: Callable[[list[FloatArray], list[tuple[int, int]], list[tuple[int, int]] | None,
                    list[int]], None],
    best: Callable[[], FloatArray],
    util: Utility,
    seed: int,
    iters: int,
    sc: Scenario,
    *,
    coin_flips: bool = False,
) -> Run:
    """``iters`` iterations of one learner against the simulated operator: ``ask()`` a batch,
    fail gaits at random (``sc.fail_rate``; never in the first batch), ``tell(batch, prefs,
    ties, failed)`` the operator's answer on the others, then score ``best()``. The operator's
    and the failures' random streams depend on ``seed`` only: every method sees the same."""
    op_rng = np.random.default_rng(10_000 + seed)
    fail_rng = np.random.default_rng(20_000 + seed)
    best_u = np.empty(iters)
    samp_u = np.empty(iters)
    times = np.empty(iters)
    cpu = np.empty(iters)
    best_actions: list[FloatArray] = []
    n_ties = 0
    for i in range(iters):
        c0, t0 = time.process_time(), time.perf_counter()
        batch = ask()
        c1, t1 = time.process_time(), time.perf_counter()
        u = util(np.asarray(batch))
        fails = [k for k in range(len(batch)) if fail_rng.random() < sc.fail_rate]
        if i == 0:
            fails = []  # the first batch walks: every method starts with one comparison
        walking = [k for k in range(len(batch)) if k not in fails]
        prefs, ties = _answer(u, op_rng, sc, walking, coin_flips)
        n_ties += ties is not None and len(ties) > 0
        c2, t2 = time.process_time(), time.perf_counter()
        tell(batch, prefs, ties, fails)
        c3, t3 = time.process_time(), time.perf_counter()
        times[i] = (t1 - t0) + (t3 - t2)
        cpu[i] = (c1 - c0) + (c3 - c2)
        samp_u[i] = float(np.mean(u))
        a_star = best()
        best_actions.append(a_star)
        best_u[i] = float(util(a_star[None, :])[0])
    changed, worse2 = _stability(best_actions, best_u)
    return Run(best_u, samp_u, times, changed, worse2, n_ties / iters, cpu)


#: Seeds the defaults were tuned on (and every earlier tuning, seeds 0-19) ...
TUNING_SEEDS = tuple(range(0, 20))
#: ... and the held-out seeds the README's figures are measured on (never tuned on).
REPORT_SEEDS = tuple(range(1000, 1010))
TABLE_ITERATIONS = (5, 10, 15, 20, 30, 50)


def _seeds(args: argparse.Namespace) -> list[int]:
    base = TUNING_SEEDS if args.seed_set == "tune" else REPORT_SEEDS
    n = args.seeds or (5 if args.quick else len(base))
    if n > len(base):
        raise SystemExit(f"--seeds {n}: the {args.seed_set} set has {len(base)} seeds")
    return list(base[:n])


def _summary(runs: list[Run], iters: int) -> dict[str, float]:
    b = np.array([r.best_u for r in runs])
    out = {f"it{c}": float(b[:, c - 1].mean()) for c in TABLE_ITERATIONS if c <= iters}
    last = min(30, iters)
    out["changed"] = float(np.nanmean(np.array([r.changed[1:last] for r in runs])))
    out["worse2"] = float(np.nanmean(np.array([r.worse2[2:last] for r in runs])))
    out["ms"] = float(1e3 * np.median(np.array([r.times[max(0, last - 6) : last] for r in runs])))
    cpu = [r.cpu[max(0, last - 6) : last] for r in runs if r.cpu is not None]
    out["cpu_ms"] = float(1e3 * np.median(np.array(cpu))) if cpu else float("nan")
    out["ties"] = float(np.mean([r.ties for r in runs]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 seeds, 30 iterations")
    ap.add_argument("--seeds", type=int, default=None, help="first N seeds of the seed set")
    ap.add_argument("--seed-set", choices=("report", "tune"), default="report",
                    help="report: the held-out seeds 1000-1009 (README); tune: seeds 0-19")
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--sigma-op", type=float, default=0.05, help="operator noise [norm. utility]")
    ap.add_argument("--fail-rate", type=float, default=0.0,
                    help="probability that a proposed gait fails (independent of its utility)")
    ap.add_argument("--fail-as", choices=("fell", "solve_failed", "timed_out"),
                    default="solve_failed", help="how a failure is told to the learner")
    ap.add_argument("--tie-band", type=float, default=0.0,
                    help="'no preference' when the perceived difference is within +-band")
    ap.add_argument("--ablation", action="store_true", help="also the cumulative ablation chain")
    ap.add_argument("--methods", default=None, help="comma-separated subset")
    ap.add_argument("--botorch", action="store_true",
                    help="also BoTorch's PairwiseGP + EUBO (needs the bench extra)")
    ap.add_argument("--families", default="bump,two_peak,gp_paper")
    ap.add_argument("--timing-iters", type=int, default=200, help="0 = skip the timing run")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--n-per-iteration", type=int, default=2,
                    help="gaits per batch; with 3 the operator names the best of three")
    args = ap.parse_args()
    seeds = _seeds(args)
    iters = args.iters or (30 if args.quick else 50)
    scenario = Scenario(sigma_op=args.sigma_op, fail_rate=args.fail_rate, fail_as=args.fail_as,
                        tie_band=args.tie_band)
    space = ActionSpace.paper_default()
    methods: dict[str, LearnerConfig | str] = dict(method_configs(space, args.ablation))
    if args.methods:
        methods = {k: v for k, v in methods.items() if k in args.methods.split(",")}
    if args.botorch:
        from benchmarks.botorch_peer import require_botorch

        require_botorch()
        methods["botorch_eubo"] = "botorch"
    families = args.families.split(",")
    print(f"seed set '{args.seed_set}': {seeds}; {scenario}", flush=True)
    res: dict[tuple[str, str], list[Run]] = {}
    t_start = time.perf_counter()
    for fam in families:
        utils = {s: make_utility(fam, space, np.random.default_rng(s)) for s in seeds}
        for name, cfg in methods.items():
            if isinstance(cfg, str):
                from benchmarks.botorch_peer import run_botorch

                runs = [run_botorch(space, utils[s], s, iters, scenario) for s in seeds]
            else:
                runs = [run_one(space, cfg, utils[s], s, iters, scenario,
                                n_per_iteration=args.n_per_iteration) for s in seeds]
            res[(fam, name)] = runs
            b = np.array([r.best_u for r in runs])
            print(
                f"  [{time.perf_counter() - t_start:7.1f}s] {fam:9s} {name:16s} "
                f"a*@10 {b[:, min(9, iters - 1)].mean():.3f} "
                f"a*@30 {b[:, min(29, iters - 1)].mean():.3f}",
                flush=True,
            )
    checkpoints = [c for c in TABLE_ITERATIONS if c <= iters]
    print(f"\nnormalized utility of a* (mean +- s.e., seeds {seeds[0]}..{seeds[-1]}, {scenario})")
    hdr = f"{'family':9s} {'method':16s} " + " ".join(f"{'it' + str(c):>13s}" for c in checkpoints)
    print(hdr + f" {'sampled@30':>13s} {'med ms':>7s}")
    for fam in families:
        for name in methods:
            runs = res[(fam, name)]
            b = np.array([r.best_u for r in runs])
            s_u = np.array([r.samp_u for r in runs])
            t = np.array([r.times for r in runs])
            cells = []
            for c in checkpoints:
                v = b[:, c - 1]
                se = v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0.0
                cells.append(f"{v.mean():.3f}+-{se:.3f}")
            sv = s_u[:, min(30, iters) - 1]
            print(
                f"{fam:9s} {name:16s} " + " ".join(f"{c:>13s}" for c in cells)
                + f" {sv.mean():.3f}        "
                + f" {1e3 * np.median(t):7.1f}"
            )
    print(f"\nall families ({len(families)} x {len(seeds)} runs): a* utility; a* changes / gets "
          "worse than 2 iterations before (iterations 2..30); ms per ask+tell at 25..30")
    print("| method | " + " | ".join(str(c) for c in checkpoints)
          + " | a* changes | worse than i-2 | ms/iter (CPU) | ties |")
    print("|---|" + "---|" * (len(checkpoints) + 4))
    for name in methods:
        sm = _summary([r for fam in families for r in res[(fam, name)]], iters)
        print(f"| {name} | " + " | ".join(f"{sm[f'it{c}']:.2f}" for c in checkpoints)
              + f" | {100 * sm['changed']:.0f} % | {100 * sm['worse2']:.1f} % | {sm['ms']:.0f}"
              + f" ({sm['cpu_ms']:.0f})"
              + f" | {100 * sm['ties']:.0f} % |")
    if not args.no_plots:
        _plots(res, families, list(methods), iters)
    if args.timing_iters:
        _timing(space, args.timing_iters, args.sigma_op, n_per_iteration=args.n_per_iteration)


def _plots(
    res: dict[tuple[str, str], list[Run]],
    families: list[str],
    names: list[str],
    iters: int,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    for k, label in ((0, "a_star"), (1, "sampled")):
        fig, axes = plt.subplots(1, len(families), figsize=(5 * len(families), 4), squeeze=False)
        for ax, fam in zip(axes[0], families, strict=True):
            x = np.arange(1, iters + 1)
            cmap = plt.get_cmap("tab20")
            colors = [cmap(i) for i in range(20)]
            for j, name in enumerate(names):
                runs = res[(fam, name)]
                v = np.array([r.best_u if k == 0 else r.samp_u for r in runs])
                m, se = v.mean(0), v.std(0, ddof=1) / np.sqrt(v.shape[0])
                style = ":" if name.startswith("alt:") else "--" if ":" in name else "-"
                width = 2.2 if name in ("default", "paper") else 1.2
                c = colors[(2 * j) % 20 if j < 10 else (2 * j + 1) % 20]
                ax.plot(x, m, style, color=c, lw=width, label=name)
                ax.fill_between(x, m - se, m + se, color=c, alpha=0.15)
            ax.set_title(fam)
            ax.set_xlabel("iteration")
            ax.set_ylabel(f"normalized utility ({label})")
            ax.set_ylim(0, 1.05)
            ax.grid(alpha=0.3)
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(OUT / f"learning_{label}.png", dpi=110)
        plt.close(fig)
    print(f"plots: {OUT}/learning_a_star.png, learning_sampled.png")


def _timing(space: ActionSpace, n_iter: int, sigma_op: float, *, n_per_iteration: int = 2
            ) -> None:
    """ask()+tell() wall time, hyperparameter fitting included, 3 seeds per operator."""
    print(f"\nask()+tell() wall time of the default (1 thread, {n_per_iteration} gaits per "
          f"batch), iterations 1..{n_iter}, 3 seeds:")
    for label, coin in (("bump operator", False), ("coin-flip operator", True)):
        ts, cs = [], []
        for seed in (123, 124, 125):
            util = make_utility("bump", space, np.random.default_rng(seed))
            r = run_one(space, LearnerConfig(), util, seed, n_iter, sigma_op, coin_flips=coin,
                        n_per_iteration=n_per_iteration)
            ts.append(r.times)
            cs.append(r.cpu)
        t, c_t = np.array(ts), np.array(cs)
        for c in (10, 50, 100, 200):
            if c <= n_iter:
                w = 1e3 * t[:, max(0, c - 6) : c + 5].ravel()  # iterations c-5 .. c+5
                cw = 1e3 * c_t[:, max(0, c - 6) : c + 5].ravel()
                print(f"  {label:18s} iteration {c:3d}: median {np.median(w):6.1f} ms, "
                      f"max {w.max():6.1f} ms (CPU: median {np.median(cw):6.1f} ms)")


if __name__ == "__main__":
    main()
