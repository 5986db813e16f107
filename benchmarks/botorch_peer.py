"""BoTorch's PairwiseGP + EUBO as a peer of LineCoSparNLP in the learning benchmark.

Each iteration fits ``botorch.models.PairwiseGP`` (Laplace approximation, BoTorch's default
kernel and priors, evidence maximization with ``fit_gpytorch_mll``) on every comparison so far,
then proposes the pair maximizing ``qExpectedUtilityOfBestOption`` (qEUBO: Astudillo et al.,
"qEUBO: a decision-theoretic acquisition function for preferential Bayesian optimization",
AISTATS 2023) over the box of normalized actions, snapped to the grid. One comparison per
iteration, the same first (uniformly random) batch as the learner with the same seed, and the
same recommendation rule as the default: ``a*`` = argmax of the posterior mean over the walked
actions.

Optional: needs the ``bench`` extra (torch, CPU build, and botorch); imported only by
``learning_bench.py --botorch``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from benchmarks.learning_bench import FloatArray, Run, Scenario, Utility, drive
from shared.action_space import ActionSpace


def require_botorch() -> None:
    """Raise ``SystemExit`` with the install steps if torch or botorch is missing."""
    try:
        import botorch  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise SystemExit(
            f"--botorch needs torch and botorch ({exc}). Install a CPU build of torch first "
            "(e.g. `.venv/bin/pip install torch==2.13.0` from a CPU wheel), then "
            "`.venv/bin/pip install -e '.[bench]'` (check that it keeps that torch)."
        ) from exc


class _Peer:
    """The BoTorch state of one run: walked actions (normalized) and comparisons."""

    def __init__(self, space: ActionSpace, seed: int, restarts: int, raw_samples: int) -> None:
        import torch

        torch.set_num_threads(1)
        torch.manual_seed(seed)
        self.torch = torch
        self.space = space
        self.rng = np.random.default_rng(seed)  # the learner's first batch with this seed
        self.restarts = restarts
        self.raw_samples = raw_samples
        self.X: list[FloatArray] = []
        self.comps: list[tuple[int, int]] = []
        self.model: Any = None
        self.pending: list[FloatArray] | None = None

    def _index(self, a: FloatArray) -> int:
        for i, x in enumerate(self.X):
            if np.array_equal(x, a):
                return i
        self.X.append(a.copy())
        return len(self.X) - 1

    def ask(self) -> list[FloatArray]:
        if self.model is None:
            first = self.space.random_grid_actions(self.rng, 2)
            self.pending = [np.asarray(p, dtype=float) for p in first]
            return self.pending
        from botorch.acquisition.preference import qExpectedUtilityOfBestOption
        from botorch.optim import optimize_acqf

        torch = self.torch
        d = self.space.dim
        acq = qExpectedUtilityOfBestOption(pref_model=self.model)
        bounds = torch.stack([torch.zeros(d), torch.ones(d)]).double()
        cand, _ = optimize_acqf(acq, bounds=bounds, q=2, num_restarts=self.restarts,
                                raw_samples=self.raw_samples)
        raw = self.space.from_normalized(cand.detach().numpy())
        pts = [np.asarray(p, dtype=float) for p in self.space.snap_many(raw)]
        if np.array_equal(pts[0], pts[1]):  # both snapped to one grid action
            while np.array_equal(pts[0], pts[1]):
                pts[1] = np.asarray(self.space.random_grid_actions(self.rng, 1)[0], dtype=float)
        self.pending = pts
        return pts

    def tell(self, batch: list[FloatArray], prefs: list[tuple[int, int]],
             walking: list[int]) -> None:
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import PairwiseGP, PairwiseLaplaceMarginalLogLikelihood

        torch = self.torch
        idx = {k: self._index(batch[k]) for k in walking}
        self.comps += [(idx[w], idx[lo]) for w, lo in prefs]
        if not self.comps:
            return
        Xt = torch.tensor(np.asarray(self.space.normalized(np.asarray(self.X))),
                          dtype=torch.double)
        Ct = torch.tensor(self.comps, dtype=torch.long)
        model = PairwiseGP(Xt, Ct)
        mll = PairwiseLaplaceMarginalLogLikelihood(model.likelihood, model)
        fit_gpytorch_mll(mll)
        self.model = model

    def best(self) -> FloatArray:
        if self.model is None:
            return self.X[0].copy()
        torch = self.torch
        Xt = torch.tensor(np.asarray(self.space.normalized(np.asarray(self.X))),
                          dtype=torch.double)
        with torch.no_grad():
            mean = self.model.posterior(Xt).mean.squeeze(-1).numpy()
        return self.X[int(np.argmax(mean))].copy()


def run_botorch(
    space: ActionSpace, util: Utility, seed: int, iters: int, sc: Scenario, *,
    restarts: int = 4, raw_samples: int = 128,
) -> Run:
    """One learning run of the peer (same operator, seeds and failures as ``run_one``).

    A failed gait (any kind) gives no comparison; a "no preference" gives none either.
    """
    peer = _Peer(space, seed, restarts, raw_samples)

    def tell(batch: list[FloatArray], prefs: list[tuple[int, int]],
             _ties: list[tuple[int, int]] | None, fails: list[int]) -> None:
        peer.tell(batch, prefs, [k for k in range(len(batch)) if k not in fails])

    return drive(peer.ask, tell, peer.best, util, seed, iters, sc)
