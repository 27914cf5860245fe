"""The power of a two-group comparison, simulated from a pilot under the clustered model.

The pilot's answers fit the random-intercept model (clustered.random_intercept): an
intercept per group and the SD of the per-person intercept, both estimated from the data.
A simulated study draws N people per group, each a random intercept and ``trials``
answers (a parametric bootstrap of the fitted model), and tests the groups with a Welch
t-test on the people's accuracies. That is the clustered test inside the loop: with equal
answers per person it is what GEE's Wald test reduces to (the robust variance of a group's
accuracy is the between-person variance of the people's accuracies over N), with t rather
than normal tails, so slightly conservative at small N; it runs vectorised over thousands
of simulated studies at once, where a GEE per study would take a minute.

The effect is the pilot's observed difference in accuracy or one the experimenter names
(the second group's accuracy, averaged over people, minus the first's). The power at each
N is a proportion of ``reps`` simulated studies, so it comes with its Clopper-Pearson 95%
interval; the recommended N for a target is the smallest whose estimate reaches it, with
the range of N where the interval straddles the target.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import optimize, special, stats
from statsmodels.stats.proportion import proportion_confint

from agents.errors import AnalysisError
from agents.stats.clustered import RandomIntercept, marginal_accuracy

TARGETS = (0.8, 0.9)
MAX_N = 5000
"""Most people per group the search considers."""


@dataclass(frozen=True)
class Estimate:
    """Simulated power at one N per group."""

    n: int
    power: float
    low: float
    high: float


@dataclass(frozen=True)
class Recommendation:
    target: float
    n: int | None
    """The smallest N per group whose power estimate reaches the target; None: not by MAX_N."""
    at_n: Estimate | None
    n_low: int | None
    """The smallest N whose interval's upper end reaches the target (optimistic)."""
    n_high: int | None
    """The smallest N whose interval's lower end reaches it (conservative)."""


@dataclass(frozen=True)
class PowerReport:
    accuracy: tuple[float, float]
    """The two groups' accuracies the simulation assumes (averaged over people)."""
    effect: float
    observed: bool
    """Whether ``effect`` is the pilot's observed difference."""
    intercept_sd: float
    trials: int
    reps: int
    alpha: float
    current: Estimate | None
    """Power at the N the study has now (the smaller group's)."""
    recommendations: list[Recommendation]

    def to_json(self) -> dict[str, object]:
        def est(e: Estimate | None) -> dict[str, object] | None:
            return None if e is None else {"n": e.n, "power": e.power, "ci95": [e.low, e.high]}

        return {
            "accuracy": list(self.accuracy),
            "effect": self.effect,
            "observed_effect": self.observed,
            "intercept_sd": self.intercept_sd,
            "trials_per_person": self.trials,
            "reps": self.reps,
            "alpha": self.alpha,
            "test": "Welch t-test on per-person accuracy (simulated clustered test)",
            "current": est(self.current),
            "recommendations": [
                {
                    "target": r.target,
                    "n_per_group": r.n,
                    "at_n": est(r.at_n),
                    "n_range": [r.n_low, r.n_high],
                }
                for r in self.recommendations
            ],
        }


def simulate(
    beta: Sequence[float],
    sd: float,
    n: int,
    trials: int,
    reps: int,
    rng: np.random.Generator,
    alpha: float = 0.05,
) -> int:
    """How many of ``reps`` simulated studies (n people per group) reject no difference."""
    eta = np.asarray(beta, dtype=float)[None, :, None] + sd * rng.standard_normal((reps, 2, n))
    accuracy = rng.binomial(trials, special.expit(eta)) / trials  # (reps, 2, n)
    means = accuracy.mean(axis=2)  # (reps, 2)
    shares = accuracy.var(axis=2, ddof=1) / n  # (reps, 2): squared SE of each mean
    se2 = shares.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (means[:, 1] - means[:, 0]) / np.sqrt(se2)
        dof = se2**2 / ((shares**2).sum(axis=1) / (n - 1))  # Welch-Satterthwaite
        p = 2 * stats.t.sf(np.abs(t), dof)
    # No spread in either group (everyone right, say): the groups differ iff their means do.
    p = np.where(se2 == 0, np.where(means[:, 0] == means[:, 1], 1.0, 0.0), p)
    return int((p < alpha).sum())


def _estimate(n: int, rejections: int, reps: int) -> Estimate:
    low, high = proportion_confint(rejections, reps, alpha=0.05, method="beta")
    return Estimate(n, rejections / reps, float(low), float(high))


def beta_for(accuracy: float, sd: float) -> float:
    """The group intercept whose accuracy averaged over people is ``accuracy``."""
    return float(optimize.brentq(lambda b: marginal_accuracy(b, sd) - accuracy, -30.0, 30.0))


def power_report(
    fit: RandomIntercept,
    trials: int,
    current_n: int | None,
    effect: float | None = None,
    reps: int = 1000,
    seed: int = 0,
    alpha: float = 0.05,
    recommend: bool = True,
) -> PowerReport:
    """Simulated power of the fitted model's two groups (or of group 0 and group 0 +
    ``effect``), at the current N and (``recommend``) at the N recommended for each of
    TARGETS: the search simulates studies of up to MAX_N people per group many times over,
    seconds of work where the current N alone is one simulation.

    Raises: AnalysisError for an effect that leaves 0..1, or no effect at all.
    """
    base = fit.marginal(0)
    observed = effect is None
    diff = fit.marginal(1) - base if effect is None else effect
    if not 0 < base + diff < 1:
        raise AnalysisError(
            f"an effect of {diff:+.3f} on the first group's accuracy {base:.3f} leaves 0..1"
        )
    if abs(diff) < 1e-9:
        raise AnalysisError("the effect is 0: there is no difference to have power for")
    beta = (beta_for(base, fit.sd), beta_for(base + diff, fit.sd))
    cache: dict[int, Estimate] = {}

    def at(n: int) -> Estimate:
        if n not in cache:
            rng = np.random.default_rng([seed, n])
            cache[n] = _estimate(n, simulate(beta, fit.sd, n, trials, reps, rng, alpha), reps)
        return cache[n]

    recommendations = [
        Recommendation(
            target,
            smallest(lambda n, t=target: at(n).power >= t),  # type: ignore[misc]
            None,
            smallest(lambda n, t=target: at(n).high >= t),  # type: ignore[misc]
            smallest(lambda n, t=target: at(n).low >= t),  # type: ignore[misc]
        )
        for target in TARGETS
        if recommend
    ]
    recommendations = [
        Recommendation(r.target, r.n, None if r.n is None else at(r.n), r.n_low, r.n_high)
        for r in recommendations
    ]
    return PowerReport(
        (base, base + diff),
        diff,
        observed,
        fit.sd,
        trials,
        reps,
        alpha,
        at(current_n) if current_n and current_n >= 2 else None,
        recommendations,
    )


def smallest(check: Callable[[int], bool]) -> int | None:
    """The smallest N in 2..MAX_N for which ``check(N)`` holds, by doubling then bisection
    (power grows with N; a noisy estimate may make the answer one of its neighbours)."""
    high = 2
    while not check(high):
        if high >= MAX_N:
            return None
        high = min(2 * high, MAX_N)
    low = max(2, high // 2)
    if check(low):
        return low
    while high - low > 1:
        mid = (low + high) // 2
        if check(mid):
            high = mid
        else:
            low = mid
    return high


def two_proportion_power(p1: float, p2: float, n: int, alpha: float = 0.05) -> float:
    """The normal-approximation power of a two-sided two-proportion z-test, n per group
    (the analytic case: no between-person variance, one answer per person)."""
    z = stats.norm.ppf(1 - alpha / 2)
    pbar = (p1 + p2) / 2
    se0 = math.sqrt(2 * pbar * (1 - pbar) / n)
    se1 = math.sqrt((p1 * (1 - p1) + p2 * (1 - p2)) / n)
    d = abs(p2 - p1)
    return float(stats.norm.cdf((d - z * se0) / se1) + stats.norm.cdf((-d - z * se0) / se1))
