"""Thompson sampling with self-sparring: a batch of distinct actions from posterior draws.

Paper: Tucker et al., ICRA 2021, Algorithm 1 (after Sui et al., "Multi-dueling bandits with
dependent arms", UAI 2017): draw ``n`` utility functions from the posterior over ``S``, take the
argmax of each; the ``n`` actions are compared pairwise.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.special import ndtr

from shared.errors import InputError

FloatArray = npt.NDArray[np.float64]


def posterior_sampler(mean: FloatArray, cov: FloatArray) -> FloatArray:
    """Factor ``F`` with ``F F^T = cov`` (eigen-decomposition, negative eigenvalues clipped).

    As the paper's code, this works for the near-singular covariances of densely spaced line
    points where a Cholesky factorization may fail.

    Args:
        mean: ``(s,)`` posterior mean (used only for the shape check).
        cov: ``(s, s)`` posterior covariance.

    Returns:
        ``(s, s)`` factor.
    """
    if cov.shape != (mean.size, mean.size):
        raise InputError("cov", f"has shape {cov.shape}", f"pass ({mean.size}, {mean.size})")
    evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
    return np.asarray(evecs * np.sqrt(np.clip(evals, 0.0, None)), dtype=float)


def draw(mean: FloatArray, factor: FloatArray, rng: np.random.Generator, n: int) -> FloatArray:
    """``(n, s)`` samples ``mean + factor @ xi``, ``xi ~ N(0, I)``."""
    xi = rng.standard_normal((factor.shape[1], n))
    return np.asarray((mean[:, None] + factor @ xi).T, dtype=float)


def self_sparring_batch(
    mean: FloatArray,
    cov: FloatArray,
    n: int,
    rng: np.random.Generator,
    *,
    max_draws: int = 50,
) -> list[int]:
    """Indices of ``n`` distinct actions, each the argmax of one posterior draw.

    Draws one function at a time; an argmax already in the batch is rejected and redrawn, up to
    ``max_draws`` draws in total (the paper's cap). If the cap is hit, the batch is completed
    with the remaining actions of highest posterior mean (so it is always distinct).

    Args:
        mean: ``(s,)`` posterior mean over the candidate set ``S``.
        cov: ``(s, s)`` posterior covariance over ``S``.
        n: batch size, ``1 <= n <= s``.
        rng: random generator.
        max_draws: cap on the number of draws.

    Returns:
        ``n`` distinct indices into ``S``.
    """
    s = mean.size
    if not 1 <= n <= s:
        raise InputError("n", f"is {n} for {s} candidates", f"ask for 1..{s} actions")
    F = posterior_sampler(mean, cov)
    chosen: list[int] = []
    draws = 0
    while len(chosen) < n and draws < max(max_draws, n):
        k = int(np.argmax(draw(mean, F, rng, 1)[0]))
        draws += 1
        if k not in chosen:
            chosen.append(k)
    if len(chosen) < n:
        for k in np.argsort(-mean, kind="stable"):
            if int(k) not in chosen:
                chosen.append(int(k))
            if len(chosen) == n:
                break
    return chosen


def expected_best_of_pair(mean: FloatArray, cov: FloatArray) -> FloatArray:
    """``(s, s)`` ``E[max(f_i, f_j)]`` under ``N(mean, cov)`` for every pair ``(i, j)``.

    The expected utility of the best option of a pair (EUBO, Lin et al., "Preference exploration
    for efficient Bayesian optimization with multiple outcomes", AISTATS 2022), in closed form:
    with ``d = mean_i - mean_j`` and ``s^2 = var(f_i - f_j)``,
    ``E[max] = mean_j + d Phi(d / s) + s phi(d / s)``. The diagonal is ``mean_i``.
    """
    d = mean[:, None] - mean[None, :]
    v = np.diag(cov)
    var = np.clip(v[:, None] + v[None, :] - 2.0 * cov, 1e-300, None)
    sd = np.sqrt(var)
    z = d / sd
    return np.asarray(
        mean[None, :] + d * ndtr(z) + sd * np.exp(-0.5 * z**2) / np.sqrt(2.0 * np.pi),
        dtype=float,
    )


def eubo_pair(mean: FloatArray, cov: FloatArray, *, anchor: int | None = None) -> list[int]:
    """The pair of distinct candidates with the largest expected utility of its best option.

    One comparison of that pair is the one-step Bayes-optimal query for the recommendation
    (Lin et al., 2022). Ties break toward the lowest indices (deterministic).

    Args:
        mean: ``(s,)`` posterior mean over the candidates (``s >= 2``).
        cov: ``(s, s)`` posterior covariance.
        anchor: if given, the pair must contain this candidate.

    Returns:
        ``[i, j]`` (``i == anchor`` when given).
    """
    s = mean.size
    if s < 2:
        raise InputError("mean", f"has {s} candidates", "pass at least two candidates")
    if cov.shape != (s, s):
        raise InputError("cov", f"has shape {cov.shape}", f"pass ({s}, {s})")
    e = expected_best_of_pair(mean, cov)
    np.fill_diagonal(e, -np.inf)
    if anchor is not None:
        return [int(anchor), int(np.argmax(e[anchor]))]
    k = int(np.argmax(e))
    return [k // s, k % s]
