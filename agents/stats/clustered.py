"""Comparisons that respect the participant: answers of one person are not independent.

The primary test of a comparison between groups is a logistic GEE (statsmodels) of
correctness on group, clustered by participant, with an exchangeable working correlation
and robust (sandwich) standard errors, bias-reduced for few clusters (Mancl and DeRouen):
a Wald test of "no difference", the odds ratio of the second group against the first and
the difference in accuracy (delta method), each with a 95% interval. Beside it, a
mixed-effects logistic model with a random intercept per participant, fitted by maximum
likelihood with Gauss-Hermite quadrature over per-person counts (``random_intercept``): its
odds ratio is conditional on the person (larger than the GEE's population-averaged one when
people differ) and its intercept SD measures how much they differ. Pearson's chi-square
over answers, the paper's test, treats answers as independent and over-rejects whenever
people differ; it is kept beside these for fidelity.

Where the same images recur across participants, answers to one image are not independent
either (an easy picture is easy for everyone): beside the others, a logistic model with
standard errors clustered two ways, by participant and by image (Cameron, Gelbach and
Miller's two-way cluster-robust covariance, statsmodels), says whether the difference
holds once images are treated as a sample too. A crossed random-intercept model (person and
image) is not fitted: statsmodels' only crossed logistic mixed model is variational Bayes,
whose 95% intervals covered the true effect in 55% of 20 simulated studies (person and image
SD 1); the two-way sandwich covered it in 94.5% of 200.

Where the data determine no finite estimate (a group all right or all wrong, a group of one
participant) a comparison carries a sentence instead of numbers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Protocol, TypeVar

import numpy as np
from scipy import optimize, special, stats
from statsmodels.genmod.cov_struct import Exchangeable
from statsmodels.genmod.families import Binomial
from statsmodels.genmod.generalized_estimating_equations import GEE
from statsmodels.genmod.generalized_linear_model import GLM
from statsmodels.tools.numdiff import approx_hess3

Z95 = 1.959963984540054
GH_NODES = 32
"""Gauss-Hermite nodes of the random-intercept likelihood (exact enough for SDs up to ~3)."""
_GH_X, _GH_W = np.polynomial.hermite.hermgauss(GH_NODES)
NORMAL_NODES = math.sqrt(2) * _GH_X
"""Nodes and weights integrating against a standard normal: sum(w f(z)) = E f(Z)."""
NORMAL_WEIGHTS = _GH_W / math.sqrt(math.pi)
PRIMARY = "GEE, participant-clustered (exchangeable, bias-reduced robust SEs)"
"""How reports name the primary test."""
BY_IMAGE = "logistic, clustered by participant and by image (two-way robust SEs)"
"""How reports name the test beside the primary where images recur."""
PAPER = "paper's test (treats answers as independent)"
"""How reports label the chi-square."""


@dataclass(frozen=True)
class Interval:
    estimate: float
    low: float
    high: float


@dataclass(frozen=True)
class Mixed:
    """The random-intercept logistic model of a two-group comparison."""

    odds_ratio: Interval
    """Second group against the first, conditional on the person."""
    p: float
    intercept_sd: float
    """SD of the per-person intercept on the log-odds scale (0: people do not differ)."""


@dataclass(frozen=True)
class ByImage:
    """A two-group comparison with errors clustered by participant and by image."""

    odds_ratio: Interval
    """Second group against the first (population-averaged)."""
    p: float
    images: int
    """Images answered by two or more participants."""


@dataclass(frozen=True)
class Clustered:
    """The participant-clustered test of groups' accuracies (GEE primary, mixed beside)."""

    groups: tuple[str, ...]
    """The first is the reference of the effect sizes."""
    n: int
    clusters: int
    wald: float | None = None
    dof: int = 1
    p: float | None = None
    odds_ratio: Interval | None = None
    """Two groups: the second against the first (population-averaged)."""
    difference: Interval | None = None
    """Two groups: the second's accuracy minus the first's."""
    mixed: Mixed | None = None
    by_image: ByImage | None = None
    """Two groups whose images recur across participants: clustered by image too."""
    note: str | None = None
    """Why the test is missing."""

    def to_json(self) -> dict[str, object]:
        return {
            "test": PRIMARY,
            "groups": list(self.groups),
            "n": self.n,
            "clusters": self.clusters,
            "wald": self.wald,
            "dof": self.dof,
            "p": self.p,
            "odds_ratio": _interval_json(self.odds_ratio),
            "difference": _interval_json(self.difference),
            "mixed": None
            if self.mixed is None
            else {
                "odds_ratio": _interval_json(self.mixed.odds_ratio),
                "p": self.mixed.p,
                "intercept_sd": self.mixed.intercept_sd,
            },
            "by_image": None
            if self.by_image is None
            else {
                "test": BY_IMAGE,
                "odds_ratio": _interval_json(self.by_image.odds_ratio),
                "p": self.by_image.p,
                "images": self.by_image.images,
            },
            "note": self.note,
        }


def _interval_json(i: Interval | None) -> list[float] | None:
    return None if i is None else [i.estimate, i.low, i.high]


def compare(
    correct: Sequence[bool] | np.ndarray,
    group: Sequence[str] | np.ndarray,
    cluster: Sequence[str] | np.ndarray,
    order: Sequence[str],
    mixed: bool = True,
    image: Sequence[str] | np.ndarray | None = None,
) -> Clustered:
    """The clustered test of accuracy between the groups ``order`` names (first: reference).

    Args:
        correct, group, cluster: one entry per answer; ``cluster`` names its participant
            (or the pair, where two people played a round together).
        mixed: also fit the random-intercept model (two groups).
        image: per answer, the image it was about ("" where unknown): two groups whose
            images recur across participants are also compared clustered by image.
    """
    y = np.asarray(correct, dtype=float)  # (n,)
    g = np.array([order.index(name) for name in group])  # (n,)
    codes = np.unique(np.asarray(cluster), return_inverse=True)[1]  # (n,)
    base = Clustered(tuple(order), len(y), int(codes.max()) + 1 if len(y) else 0)
    if note := _no_test(y, g, codes, order):
        return _with(base, note=note)
    exog = np.column_stack([np.ones_like(y), *(g == k for k in range(1, len(order)))])
    fit = gee_fit(y, exog, codes)
    if fit is None:
        return _with(base, note=NO_GEE)
    b, cov = fit
    dof = len(order) - 1
    wald = float(b[1:] @ np.linalg.solve(cov[1:, 1:], b[1:]))
    result = _with(base, wald=wald, dof=dof, p=float(stats.chi2.sf(wald, dof)))
    if len(order) != 2:
        return result
    se = math.sqrt(cov[1, 1])
    p0, p1 = special.expit(b[0]), special.expit(b[0] + b[1])
    grad = np.array([p1 * (1 - p1) - p0 * (1 - p0), p1 * (1 - p1)])
    diff_se = math.sqrt(float(grad @ cov @ grad))
    return _with(
        result,
        odds_ratio=Interval(*np.exp([b[1], b[1] - Z95 * se, b[1] + Z95 * se]).tolist()),
        difference=Interval(p1 - p0, p1 - p0 - Z95 * diff_se, p1 - p0 + Z95 * diff_se),
        mixed=_mixed(y, g, codes) if mixed else None,
        by_image=None if image is None else _by_image(y, g, codes, np.asarray(image, dtype=str)),
    )


def _by_image(y: np.ndarray, g: np.ndarray, codes: np.ndarray, image: np.ndarray) -> ByImage | None:
    """The two-way (participant, image) clustered logistic test; None where no image is
    answered by two or more participants (or an image is unknown) or the fit fails."""
    if (image == "").any():
        return None
    images = np.unique(image, return_inverse=True)[1]
    people_per_image = np.bincount(np.unique(np.column_stack([images, codes]), axis=0)[:, 0])
    recurring = int((people_per_image >= 2).sum())
    if recurring == 0:
        return None
    exog = np.column_stack([np.ones_like(y), g == 1])
    groups = np.column_stack([codes, images])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # perfect-separation and domain warnings: checked below
        try:
            fit = GLM(y, exog, family=Binomial()).fit(
                cov_type="cluster", cov_kwds={"groups": groups}
            )
        except (ValueError, np.linalg.LinAlgError):
            return None
    b, se = float(fit.params[1]), float(fit.bse[1])
    if not (math.isfinite(b) and math.isfinite(se) and se > 0):
        return None
    odds = Interval(*np.exp([b, b - Z95 * se, b + Z95 * se]).tolist())
    return ByImage(odds, float(2 * stats.norm.sf(abs(b) / se)), recurring)


def _with(c: Clustered, **changes: object) -> Clustered:
    return replace(c, **changes)  # type: ignore[arg-type]


def _no_test(y: np.ndarray, g: np.ndarray, codes: np.ndarray, order: Sequence[str]) -> str | None:
    """Why the groups have no finite clustered comparison (None: they have one)."""
    if len(order) < 2:
        return "one group: nothing to compare"
    for k, name in enumerate(order):
        mine = g == k
        people = len(set(codes[mine].tolist()))
        if people < 2:
            return f"{name} has {people} participant(s): a clustered test needs 2 or more per group"
        if y[mine].all() or not y[mine].any():
            outcome = "right" if y[mine].all() else "wrong"
            return f"every answer of {name} was {outcome}: the odds ratio is not finite"
    return None


NO_GEE = (
    "the GEE gave no test: it did not converge, or its robust covariance is singular "
    "(too few participants, or groups that differ in none of them)"
)
SINGULAR = 1e-10
"""The smallest eigenvalue of the effects' covariance, relative to the largest variance of
the fit: below it, the eigenvalue is rounding (of either sign, by CPU), and a test or an
interval from it meaningless."""


def gee_fit(
    y: np.ndarray, exog: np.ndarray, codes: np.ndarray, maxiter: int = 60
) -> tuple[np.ndarray, np.ndarray] | None:
    """A logistic GEE's coefficients and bias-reduced robust covariance (``exog``'s first
    column: the intercept); None if it did not converge or the covariance of the effects
    (all but the intercept) is singular, as with very few participants it can be. The
    intercept's own variance may be zero (a reference group every participant of which
    answers alike): the effects' tests stand."""
    model = GEE(y, exog, groups=codes, family=Binomial(), cov_struct=Exchangeable())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence and domain warnings: checked below
        # Mancl and DeRouen's bias-reduced sandwich: the plain one is too small with few
        # clusters (null rejection 8% at 10 people per group, 5.3% with this; 300 studies).
        fit = model.fit(maxiter=maxiter, cov_type="bias_reduced")
    params, cov = np.asarray(fit.params), np.asarray(fit.cov_params())
    if not (np.isfinite(params).all() and np.isfinite(cov).all()) or fit.converged is False:
        return None
    effects = cov[1:, 1:]
    if np.linalg.eigvalsh((effects + effects.T) / 2).min() <= SINGULAR * np.abs(cov).max():
        return None
    return params, cov


def slope(
    correct: Sequence[bool] | np.ndarray, x: Sequence[float] | np.ndarray, cluster: Sequence[str]
) -> tuple[Interval, float] | None:
    """GEE slope of log-odds on ``x`` (round number), clustered, with its 95% interval and
    p-value; None if the GEE gave no test (see gee_fit)."""
    y = np.asarray(correct, dtype=float)
    xs = np.asarray(x, dtype=float)
    codes = np.unique(np.asarray(cluster), return_inverse=True)[1]
    fit = gee_fit(y, np.column_stack([np.ones_like(xs), xs]), codes)
    if fit is None:
        return None
    b, cov = fit
    se = math.sqrt(cov[1, 1])
    p = float(2 * stats.norm.sf(abs(b[1]) / se))  # se > 0: gee_fit refuses a singular fit
    return Interval(float(b[1]), float(b[1] - Z95 * se), float(b[1] + Z95 * se)), p


# --- the random-intercept model ------------------------------------------------------------


@dataclass(frozen=True)
class RandomIntercept:
    """Maximum-likelihood fit of logit P(right) = beta[group] + u_person, u ~ N(0, sd^2)."""

    beta: np.ndarray
    """(groups,) intercepts on the log-odds scale."""
    cov: np.ndarray
    """(groups, groups) covariance of ``beta`` (inverse observed information)."""
    sd: float

    def marginal(self, group: int) -> float:
        """The group's accuracy averaged over people."""
        return marginal_accuracy(float(self.beta[group]), self.sd)


def marginal_accuracy(beta: float, sd: float) -> float:
    """E[expit(beta + sd Z)], Z standard normal: the accuracy averaged over people."""
    return float(NORMAL_WEIGHTS @ special.expit(beta + sd * NORMAL_NODES))


def person_counts(
    correct: np.ndarray, group: np.ndarray, codes: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per (person, group) cell: its person code, group, right answers and answers."""
    cells, cell_of = np.unique(np.column_stack([codes, group]), axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    right = np.bincount(cell_of, weights=correct, minlength=len(cells))
    total = np.bincount(cell_of, minlength=len(cells)).astype(float)
    return cells[:, 0], cells[:, 1], right, total


def random_intercept(
    person: np.ndarray, group: np.ndarray, right: np.ndarray, total: np.ndarray
) -> RandomIntercept | None:
    """Fit the random-intercept model to per-(person, group) counts (``person_counts``).

    A person may sit in several groups (their intercept is shared). None if the fit fails.
    """
    groups = int(group.max()) + 1
    order = np.argsort(person, kind="stable")
    person, group, right, total = person[order], group[order], right[order], total[order]
    starts = np.flatnonzero(np.r_[True, person[1:] != person[:-1]])  # each person's first cell
    wrong = total - right

    def nll(theta: np.ndarray) -> float:
        eta = theta[group][:, None] + math.exp(theta[-1]) * NORMAL_NODES[None, :]  # (cells, q)
        cell_ll = right[:, None] * special.log_expit(eta) + wrong[:, None] * special.log_expit(-eta)
        per_person = np.add.reduceat(cell_ll, starts, axis=0)  # (persons, q)
        return -float(special.logsumexp(per_person, b=NORMAL_WEIGHTS[None, :], axis=1).sum())

    rates = np.bincount(group, weights=right) / np.bincount(group, weights=total)
    start = np.append(special.logit(np.clip(rates, 0.02, 0.98)), math.log(0.5))
    bounds = [(-15.0, 15.0)] * groups + [(math.log(1e-3), math.log(10.0))]
    fit = optimize.minimize(nll, start, method="L-BFGS-B", bounds=bounds)
    if not fit.success or not np.isfinite(fit.x).all():
        return None
    # The betas' covariance from their own block of the observed information: the SD's
    # log may sit on its bound (people do not differ), where the full Hessian is singular.
    hess = approx_hess3(fit.x[:-1], lambda b: nll(np.append(b, fit.x[-1])))
    try:
        cov = np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(cov).all() or (np.diag(cov) <= 0).any():
        return None
    sd = math.exp(fit.x[-1])
    return RandomIntercept(fit.x[:-1], cov, 0.0 if sd <= 1.001e-3 else sd)


def _mixed(y: np.ndarray, g: np.ndarray, codes: np.ndarray) -> Mixed | None:
    fit = random_intercept(*person_counts(y, g, codes))
    if fit is None:
        return None
    d = float(fit.beta[1] - fit.beta[0])
    se = math.sqrt(float(fit.cov[0, 0] + fit.cov[1, 1] - 2 * fit.cov[0, 1]))
    return Mixed(
        Interval(*np.exp([d, d - Z95 * se, d + Z95 * se]).tolist()),
        float(2 * stats.norm.sf(abs(d) / se)),
        fit.sd,
    )


# --- the words reports print --------------------------------------------------------------


def text(c: Clustered) -> str:
    """One line for a report: the same on the admin page and in ``protocomm analyze``."""
    if c.note is not None or c.p is None:
        return f"clustered test: {c.note}"
    head = (
        f"GEE Wald chi2({c.dof}) = {c.wald:.2f}, p = {c.p:.3g} "
        f"({c.n} answers of {c.clusters} participants)"
    )
    if c.odds_ratio is None or c.difference is None:
        return head
    o, d = c.odds_ratio, c.difference
    line = (
        f"{head}; {c.groups[1]} vs {c.groups[0]}: accuracy difference {d.estimate:+.3f} "
        f"[{d.low:+.3f}, {d.high:+.3f}], odds ratio {o.estimate:.2f} [{o.low:.2f}, {o.high:.2f}]"
    )
    if (m := c.mixed) is not None:
        line += (
            f"; mixed model (random intercept per participant, SD {m.intercept_sd:.2f}): "
            f"odds ratio {m.odds_ratio.estimate:.2f} [{m.odds_ratio.low:.2f}, "
            f"{m.odds_ratio.high:.2f}], p = {m.p:.3g}"
        )
    if (i := c.by_image) is not None:
        line += (
            f"; clustered by participant and image ({i.images} images recur): odds ratio "
            f"{i.odds_ratio.estimate:.2f} [{i.odds_ratio.low:.2f}, {i.odds_ratio.high:.2f}], "
            f"p = {i.p:.3g}"
        )
    return line


class Answer(Protocol):
    @property
    def correct(self) -> bool: ...

    @property
    def image(self) -> str:
        """The image the answer was about ("" where unknown)."""
        ...


A = TypeVar("A", bound=Answer)


def compare_sets(sets: Mapping[str, Sequence[A]], cluster: Callable[[A], str]) -> Clustered:
    """``compare`` of named sets of answers (the first set is the reference), by image too
    where their images recur."""
    rows = [(r, name) for name, members in sets.items() for r in members]
    return compare(
        [r.correct for r, _ in rows], [name for _, name in rows], [cluster(r) for r, _ in rows],
        list(sets), image=[r.image for r, _ in rows],
    )  # fmt: skip
