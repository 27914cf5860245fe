"""Simulated power against analytic cases.

Without between-person variance and one answer per person, the simulated clustered test
(Welch's t on people's accuracies) is the two-proportion test, whose power has a formula.
A simulated power from R studies has binomial SE sqrt(p (1 - p) / R); the tolerances are
3 SE plus 0.01 for the normal approximation in the formula (t vs z, pooled vs unpooled
variance: both under 0.005 at these sizes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize

from agents.errors import AnalysisError
from agents.stats import clustered, power

P1, P2 = 0.6, 0.7


def fit(sd: float) -> clustered.RandomIntercept:
    """A fitted model whose groups' accuracies (averaged over people) are P1 and P2."""
    beta = np.array([power.beta_for(P1, sd), power.beta_for(P2, sd)])
    return clustered.RandomIntercept(beta, np.eye(2), sd)


def test_no_person_variance_gives_the_two_proportion_test_power() -> None:
    reps, n = 4000, 300
    model = fit(0.0)
    rejected = power.simulate(model.beta, 0.0, n, 1, reps, np.random.default_rng(0))
    analytic = power.two_proportion_power(P1, P2, n)
    se = math.sqrt(analytic * (1 - analytic) / reps)
    assert abs(rejected / reps - analytic) <= 3 * se + 0.01, (rejected / reps, analytic)


def test_the_recommended_n_brackets_the_analytic_n() -> None:
    report = power.power_report(fit(0.0), trials=1, current_n=None, reps=1000)
    assert report.accuracy == pytest.approx((P1, P2)) and report.observed
    for rec in report.recommendations:
        exact = optimize.brentq(
            lambda n, t=rec.target: power.two_proportion_power(P1, P2, n) - t, 10, 5000
        )
        assert rec.n is not None and rec.at_n is not None
        assert rec.n_low is not None and rec.n_high is not None
        assert rec.at_n.low <= rec.target <= rec.at_n.high or rec.at_n.power >= rec.target
        # The simulation's own uncertainty: the analytic N lies in its range (+- 3% slack
        # for the formula's approximation).
        assert 0.97 * rec.n_low <= exact <= 1.03 * rec.n_high, (rec, exact)


def test_people_who_differ_need_more_of_them() -> None:
    """With a per-person SD of 1 and 10 answers each, power is well below what the
    independent-answers formula promises for the same 10 N answers."""
    n, trials, reps = 40, 10, 2000
    model = fit(1.0)
    rejected = power.simulate(model.beta, 1.0, n, trials, reps, np.random.default_rng(1))
    naive = power.two_proportion_power(P1, P2, n * trials)
    assert rejected / reps < naive - 0.15, (rejected / reps, naive)


def test_a_named_effect_sets_the_second_accuracy() -> None:
    report = power.power_report(fit(0.8), trials=5, current_n=20, effect=0.2, reps=200)
    assert report.accuracy == pytest.approx((P1, P1 + 0.2)) and not report.observed
    assert report.current is not None and report.current.n == 20
    assert report.current.low <= report.current.power <= report.current.high


@pytest.mark.parametrize(("effect", "message"), [(0.5, "leaves 0..1"), (0.0, "the effect is 0")])
def test_an_impossible_effect_is_one_sentence(effect: float, message: str) -> None:
    with pytest.raises(AnalysisError, match=message):
        power.power_report(fit(0.5), trials=5, current_n=None, effect=effect, reps=100)
