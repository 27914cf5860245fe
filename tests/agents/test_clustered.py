"""The participant-clustered tests on simulated studies with known effects and known
between-person variance.

Each coverage check runs 200 simulated studies: a 95% interval's coverage then has a
binomial SE of sqrt(.95 * .05 / 200) = 0.015, and we accept 0.95 +- 3 SE (0.905 to 0.995)
so that a correct interval fails by chance about once in 400 runs (the seeds are fixed,
so a run is reproducible).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import special, stats
from statsmodels.discrete.discrete_model import Logit
from statsmodels.genmod.cov_struct import Exchangeable
from statsmodels.genmod.families import Binomial
from statsmodels.genmod.generalized_estimating_equations import GEE
from statsmodels.genmod.generalized_linear_model import GLM

from agents.stats import clustered

REPS = 200
TOLERANCE = 3 * math.sqrt(0.95 * 0.05 / REPS)
PERSONS, TRIALS = 30, 10
B0, B1, SD = 0.5, 0.4, 1.0
"""Log-odds of group a, the log-odds ratio of b (conditional on the person), intercept SD."""


def simulate(
    rng: np.random.Generator, b1: float = B1, sd: float = SD
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One study: PERSONS per group, TRIALS answers each, a random intercept per person."""
    in_b = np.repeat([0, 1], PERSONS)
    eta = B0 + b1 * in_b + rng.normal(0.0, sd, 2 * PERSONS)
    right = rng.random((2 * PERSONS, TRIALS)) < special.expit(eta)[:, None]
    group = np.repeat(np.where(in_b == 1, "b", "a"), TRIALS)
    person = np.repeat([f"p{i}" for i in range(2 * PERSONS)], TRIALS)
    return right.ravel(), group, person


def test_the_gee_is_statsmodels_own_fit() -> None:
    y, group, person = simulate(np.random.default_rng(0))
    result = clustered.compare(y, group, person, ["a", "b"])
    codes = np.unique(person, return_inverse=True)[1]
    exog = np.column_stack([np.ones(len(y)), group == "b"])
    fit = GEE(y.astype(float), exog, groups=codes, family=Binomial(), cov_struct=Exchangeable())
    ref = fit.fit(cov_type="bias_reduced")
    assert result.odds_ratio is not None and result.p is not None
    assert result.odds_ratio.estimate == pytest.approx(math.exp(ref.params[1]), rel=1e-6)
    low, high = np.exp(ref.conf_int()[1])
    assert (result.odds_ratio.low, result.odds_ratio.high) == pytest.approx((low, high), rel=1e-6)
    assert result.p == pytest.approx(ref.pvalues[1], rel=1e-5)
    assert result.clusters == 2 * PERSONS and result.n == 2 * PERSONS * TRIALS


def test_intervals_cover_the_true_effects() -> None:
    """GEE's odds ratio and accuracy difference are population-averaged: their truth is the
    marginal accuracies' (integrated over people); the mixed model's is B1 itself."""
    rng = np.random.default_rng(1)
    pa = clustered.marginal_accuracy(B0, SD)
    pb = clustered.marginal_accuracy(B0 + B1, SD)
    true_or, true_diff = pb / (1 - pb) / (pa / (1 - pa)), pb - pa
    covered = np.zeros(3)
    sds = []
    for _ in range(REPS):
        r = clustered.compare(*simulate(rng), ["a", "b"])
        assert r.odds_ratio and r.difference and r.mixed
        covered += [
            r.odds_ratio.low <= true_or <= r.odds_ratio.high,
            r.difference.low <= true_diff <= r.difference.high,
            r.mixed.odds_ratio.low <= math.exp(B1) <= r.mixed.odds_ratio.high,
        ]
        sds.append(r.mixed.intercept_sd)
    assert np.abs(covered / REPS - 0.95).max() <= TOLERANCE, covered / REPS
    # The between-person SD is recovered (ML is biased low by a few percent at 60 people).
    assert np.mean(sds) == pytest.approx(SD, abs=0.1)


def test_the_independent_answers_test_over_rejects_and_the_clustered_one_does_not() -> None:
    """No effect, people differ (SD 1): the chi-square over answers rejects far more often
    than 5%; the GEE stays within 5% + 3 binomial SE."""
    rng = np.random.default_rng(2)
    chi_rejects = gee_rejects = 0
    for _ in range(REPS):
        y, group, person = simulate(rng, b1=0.0)
        table = [[y[group == g].sum(), (~y[group == g]).sum()] for g in "ab"]
        chi_rejects += stats.chi2_contingency(table, correction=False).pvalue < 0.05
        p = clustered.compare(y, group, person, ["a", "b"], mixed=False).p
        assert p is not None
        gee_rejects += p < 0.05
    se = math.sqrt(0.05 * 0.95 / REPS)
    assert gee_rejects / REPS <= 0.05 + 3 * se
    assert chi_rejects / REPS >= 0.10, chi_rejects / REPS


def test_without_person_variance_the_mixed_model_is_the_logistic_regression() -> None:
    rng = np.random.default_rng(3)
    y, group, person = simulate(rng, sd=0.0)
    codes = np.unique(person, return_inverse=True)[1]
    g = (group == "b").astype(int)
    fit = clustered.random_intercept(*clustered.person_counts(y.astype(float), g, codes))
    ref = Logit(y.astype(float), np.column_stack([np.ones(len(y)), g])).fit(disp=0)
    assert fit is not None
    # Same model once the SD is 0 (its ML estimate here is at or near the boundary).
    assert fit.beta[1] - fit.beta[0] == pytest.approx(ref.params[1], abs=0.02)
    assert fit.sd < 0.3


def test_a_group_all_right_has_a_sentence_instead_of_numbers() -> None:
    y = [True] * 6 + [True, False] * 3
    group = ["a"] * 6 + ["b"] * 6
    person = ["1", "1", "2", "2", "3", "3", "4", "4", "5", "5", "6", "6"]
    result = clustered.compare(y, group, person, ["a", "b"])
    assert (
        result.p is None
        and result.note == "every answer of a was right: the odds ratio is not finite"
    )
    one = clustered.compare(y, group, ["1"] * 6 + ["2"] * 6, ["a", "b"])
    assert one.note is not None and "1 participant(s)" in one.note


def test_groups_that_differ_in_no_participant_get_a_sentence_not_numbers() -> None:
    """Each of two people answers the same in both groups (a caption study's two captioners,
    say): the robust covariance is zero up to rounding, whose sign depends on the CPU; a
    negative variance once ended the request in a traceback."""
    y, group, person = [], [], []
    for who, right, answers in (("1", 10, 23), ("2", 13, 27)):
        for name in ("a", "b"):
            y += [True] * right + [False] * (answers - right)
            group += [name] * answers
            person += [who] * answers
    result = clustered.compare(y, group, person, ["a", "b"], image=[""] * len(y))
    assert (result.n, result.clusters, result.p, result.odds_ratio) == (100, 2, None, None)
    assert result.note == clustered.NO_GEE


def simulate_images(
    rng: np.random.Generator, images: int = 20, answers: int = 20
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """No effect; people differ (SD 0.5) and images differ more (SD 1), and each group sees
    images of its own (``images`` each, drawn with replacement): the design in which the
    images' sample is part of the difference (the "language-as-fixed-effect fallacy")."""
    in_b = np.repeat([0, 1], PERSONS // 2)
    person = np.repeat(np.arange(PERSONS), answers)
    image = np.repeat(in_b, answers) * images + rng.integers(images, size=len(person))
    eta = 0.5 + rng.normal(0, 0.5, PERSONS)[person] + rng.normal(0, 1.0, 2 * images)[image]
    right = rng.random(len(eta)) < special.expit(eta)
    group = np.where(np.repeat(in_b, answers) == 1, "b", "a")
    return right, group, person.astype(str), np.char.add("test-", image.astype(str))


def test_where_images_recur_the_test_clustered_by_image_holds_its_level() -> None:
    """No effect, images nested in groups: the participant-clustered GEE over-rejects
    (images are a sample too); the two-way (participant, image) test does not, up to its
    small-sample liberality with 40 images (within 5% + 3 binomial SE at 100 studies)."""
    rng = np.random.default_rng(5)
    gee_rejects = image_rejects = 0
    reps = REPS // 2
    for _ in range(reps):
        y, group, person, image = simulate_images(rng)
        result = clustered.compare(y, group, person, ["a", "b"], mixed=False, image=image)
        assert result.p is not None and result.by_image is not None
        assert result.by_image.images == 40
        gee_rejects += result.p < 0.05
        image_rejects += result.by_image.p < 0.05
    se = math.sqrt(0.05 * 0.95 / reps)
    assert image_rejects / reps <= 0.05 + 3 * se, image_rejects / reps
    assert gee_rejects / reps >= 0.12, gee_rejects / reps


def test_the_test_by_image_is_statsmodels_two_way_clustered_fit_and_is_reported() -> None:
    y, group, person, image = simulate_images(np.random.default_rng(6))
    result = clustered.compare(y, group, person, ["a", "b"], image=image)
    exog = np.column_stack([np.ones(len(y)), group == "b"])
    groups = np.column_stack(
        [np.unique(person, return_inverse=True)[1], np.unique(image, return_inverse=True)[1]]
    )
    ref = GLM(y.astype(float), exog, family=Binomial()).fit(
        cov_type="cluster", cov_kwds={"groups": groups}
    )
    by_image = result.by_image
    assert by_image is not None
    assert by_image.odds_ratio.estimate == pytest.approx(math.exp(ref.params[1]), rel=1e-6)
    assert by_image.p == pytest.approx(ref.pvalues[1], rel=1e-5)
    reported = result.to_json()["by_image"]
    assert isinstance(reported, dict) and reported["images"] == 40
    assert reported["test"] == clustered.BY_IMAGE
    assert "clustered by participant and image (40 images recur)" in clustered.text(result)


def test_images_that_do_not_recur_or_are_unknown_get_no_test_by_image() -> None:
    y, group, person = simulate(np.random.default_rng(7))
    once = [f"test-{i}" for i in range(len(y))]  # every answer its own image
    assert clustered.compare(y, group, person, ["a", "b"], image=once).by_image is None
    unknown = [""] * len(y)
    assert clustered.compare(y, group, person, ["a", "b"], image=unknown).by_image is None
    plain = clustered.compare(y, group, person, ["a", "b"])
    assert plain.by_image is None and "image" not in clustered.text(plain)


def test_a_clustered_slope_covers_the_true_learning_rate() -> None:
    """Learning: logit = b0 + u + slope * round; the GEE slope's interval covers it (the
    slope is the same marginally up to attenuation: checked at a small SD, 0.3)."""
    rng = np.random.default_rng(4)
    rounds = np.tile(np.arange(1, 11), 40)
    person = np.repeat(np.arange(40).astype(str), 10)
    covered = 0
    for _ in range(REPS // 2):
        u = np.repeat(rng.normal(0, 0.3, 40), 10)
        y = rng.random(400) < special.expit(-0.5 + u + 0.15 * rounds)
        fit = clustered.slope(y, rounds, person)
        assert fit is not None
        covered += fit[0].low <= 0.15 <= fit[0].high
    # 100 runs: SE 0.022; the marginal slope is ~0.15 * 0.98 (attenuation), inside.
    assert abs(covered / (REPS // 2) - 0.95) <= 3 * math.sqrt(0.95 * 0.05 / (REPS // 2))
