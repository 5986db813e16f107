"""Learning benchmark for LineCoSparNLP: a simulated operator with a hidden utility.

The operator answers each pairwise comparison with probit noise,
``P(a > b) = Phi((U(a) - U(b)) / (sqrt(2) sigma_op))``, ``U`` normalized to [0, 1] over the grid.
Utility families (on the action space of the paper, Table I):

* ``bump``: one smooth Gaussian bump at a uniformly random optimum, widths >= 0.3 of each range;
* ``two_peak``: a mixture of two such bumps (second peak 0.5-0.9 of the first);
* ``gp_paper``: GP samples with the paper's lengthscales (raw units; random Fourier features).

Metrics per iteration, averaged over seeds: normalized utility of ``a*`` (qEUBO-style) and mean
normalized utility of the batch's actions (CoSpar-style). Also the wall time of ask()+tell().

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/learning_bench.py [--quick] [--ablation]``.
Writes PNG plots to ``benchmarks/out/`` and prints a table.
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
from scipy.special import ndtr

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


def method_configs(space: ActionSpace, ablation: bool) -> dict[str, LearnerConfig]:
    paper = LearnerConfig.paper(space)
    out = {
        "default": LearnerConfig(),
        "paper": paper,
        "linecospar_lag2": LearnerConfig.paper(space, line_anchor_lag=2, name="linecospar_lag2"),
        "random": LearnerConfig(acquisition="random", name="random"),
    }
    if ablation:
        # the chain from the paper to the default, one change at a time ...
        d = LearnerConfig()
        fit = d.model_copy(
            update={"name": "A:paper+fit", "line_kind": "paper", "snap_to_grid": False,
                    "n_lines": 1, "thompson_temperature": 1.0}
        )
        iso = fit.model_copy(
            update={"name": "B:A+iso_lines", "line_kind": "isotropic", "snap_to_grid": True}
        )
        multi = iso.model_copy(update={"name": "C:B+5_lines", "n_lines": 5})
        # (C + thompson_temperature 0.2 = the default)
        # ... and alternatives measured on top of the default but not adopted
        alts = [
            d.model_copy(update={"name": "alt:lcb_best", "best_rule": "lcb"}),
            d.model_copy(update={"name": "alt:probable", "best_rule": "probable"}),
            d.model_copy(update={"name": "alt:incumbent", "batch_rule": "incumbent"}),
            d.model_copy(update={"name": "alt:grad_line", "gradient_line": True}),
            d.model_copy(update={"name": "alt:50_random", "n_random_candidates": 50}),
        ]
        out.update({c.name: c for c in (fit, iso, multi, *alts)})
    return out


def run_one(
    space: ActionSpace,
    cfg: LearnerConfig,
    util: Utility,
    seed: int,
    iters: int,
    sigma_op: float,
    *,
    coin_flips: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One learning run; ``coin_flips`` makes the operator answer at random (timing)."""
    learner = LineCoSparNLP(space, n_per_iteration=2, random_seed=seed, config=cfg)
    op_rng = np.random.default_rng(10_000 + seed)
    best_u = np.empty(iters)
    samp_u = np.empty(iters)
    times = np.empty(iters)
    for i in range(iters):
        t0 = time.perf_counter()
        batch = learner.ask()
        t1 = time.perf_counter()
        u = util(np.asarray(batch))
        p = 0.5 if coin_flips else ndtr((u[0] - u[1]) / (np.sqrt(2.0) * sigma_op))
        pref = [(0, 1)] if op_rng.random() < p else [(1, 0)]
        t2 = time.perf_counter()
        learner.tell(pref)
        t3 = time.perf_counter()
        times[i] = (t1 - t0) + (t3 - t2)
        samp_u[i] = float(np.mean(u))
        best_u[i] = float(util(learner.best()[None, :])[0])
    return best_u, samp_u, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 seeds, 30 iterations")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--sigma-op", type=float, default=0.05, help="operator noise [norm. utility]")
    ap.add_argument("--ablation", action="store_true", help="also the cumulative ablation chain")
    ap.add_argument("--methods", default=None, help="comma-separated subset")
    ap.add_argument("--families", default="bump,two_peak,gp_paper")
    ap.add_argument("--timing-iters", type=int, default=200, help="0 = skip the timing run")
    args = ap.parse_args()
    seeds = args.seeds or (5 if args.quick else 20)
    iters = args.iters or (30 if args.quick else 50)
    space = ActionSpace.paper_default()
    methods = method_configs(space, args.ablation)
    if args.methods:
        methods = {k: v for k, v in methods.items() if k in args.methods.split(",")}
    families = args.families.split(",")
    res: dict[tuple[str, str], tuple[FloatArray, FloatArray, FloatArray]] = {}
    t_start = time.perf_counter()
    for fam in families:
        utils = [make_utility(fam, space, np.random.default_rng(s)) for s in range(seeds)]
        for name, cfg in methods.items():
            runs = [run_one(space, cfg, utils[s], s, iters, args.sigma_op) for s in range(seeds)]
            res[(fam, name)] = tuple(np.array([r[k] for r in runs]) for k in range(3))  # type: ignore[assignment]
            b = res[(fam, name)][0]
            print(
                f"  [{time.perf_counter() - t_start:7.1f}s] {fam:9s} {name:16s} "
                f"a*@30 {b[:, min(29, iters - 1)].mean():.3f}",
                flush=True,
            )
    checkpoints = [c for c in (10, 20, 30, 50) if c <= iters]
    print(f"\nnormalized utility of a* (mean +- s.e., {seeds} seeds, sigma_op={args.sigma_op})")
    hdr = f"{'family':9s} {'method':16s} " + " ".join(f"{'it' + str(c):>13s}" for c in checkpoints)
    print(hdr + f" {'sampled@30':>13s} {'med ms':>7s}")
    for fam in families:
        for name in methods:
            b, s_u, t = res[(fam, name)]
            cells = []
            for c in checkpoints:
                v = b[:, c - 1]
                cells.append(f"{v.mean():.3f}+-{v.std(ddof=1) / np.sqrt(len(v)):.3f}")
            sv = s_u[:, min(30, iters) - 1]
            print(
                f"{fam:9s} {name:16s} " + " ".join(f"{c:>13s}" for c in cells)
                + f" {sv.mean():.3f}+-{sv.std(ddof=1) / np.sqrt(len(sv)):.3f}"
                + f" {1e3 * np.median(t):7.1f}"
            )
    if "default" in methods and "paper" in methods and iters >= 30:
        print("\ntargets at iteration 30 (default >= 0.9 on smooth families, ahead of paper):")
        for fam in families:
            d = res[(fam, "default")][0][:, 29]
            p = res[(fam, "paper")][0][:, 29]
            diff = d - p
            se = np.sqrt(d.var(ddof=1) / d.size + p.var(ddof=1) / p.size)
            ok = (d.mean() >= 0.9 or fam == "gp_paper") and d.mean() > p.mean()
            print(f"  {fam:9s} default {d.mean():.3f} paper {p.mean():.3f} "
                  f"ratio {d.mean() / p.mean():.2f} diff {diff.mean():+.3f}+-{se:.3f} "
                  f"{'PASS' if ok else 'MISS'}")
    _plots(res, families, list(methods), iters)
    if args.timing_iters:
        _timing(space, args.timing_iters, args.sigma_op)


def _plots(
    res: dict[tuple[str, str], tuple[FloatArray, FloatArray, FloatArray]],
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
                v = res[(fam, name)][k]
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


def _timing(space: ActionSpace, n_iter: int, sigma_op: float) -> None:
    """ask()+tell() wall time, hyperparameter fitting included, 3 seeds per operator."""
    print(f"\nask()+tell() wall time of the default (1 thread), iterations 1..{n_iter}, 3 seeds:")
    for label, coin in (("bump operator", False), ("coin-flip operator", True)):
        ts = []
        for seed in (123, 124, 125):
            util = make_utility("bump", space, np.random.default_rng(seed))
            ts.append(run_one(space, LearnerConfig(), util, seed, n_iter, sigma_op,
                              coin_flips=coin)[2])
        t = np.array(ts)
        for c in (10, 50, 100, 200):
            if c <= n_iter:
                w = 1e3 * t[:, max(0, c - 6) : c + 5].ravel()  # iterations c-5 .. c+5
                print(f"  {label:18s} iteration {c:3d}: median {np.median(w):6.1f} ms, "
                      f"max {w.max():6.1f} ms")


if __name__ == "__main__":
    main()
