"""The noisy-channel theory: Monte Carlo vs closed forms, the appendix, optimization, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ndtr

from agents import cli, theory
from agents.config import build
from agents.errors import ConfigError

R_BLOCK = [[1, 1, 0], [1, 1, 0], [0, 0, 1]]
SKEWED = [0.499, 0.499, 0.002]


def test_two_token_closed_form_matches_textbook_error_rate() -> None:
    # Equal priors, R = I: error probability is Phi(-d / (2 sigma)).
    game = theory.Game.create([[0.0, 0.0], [1.0, 1.0]], sigma=0.6)
    d = math.sqrt(2.0)
    assert theory.exact_expected_reward(game) == pytest.approx(1 - ndtr(-d / 1.2), abs=1e-12)


@pytest.mark.parametrize(
    ("tokens", "prior", "reward", "sigma"),
    [
        ([[0.2, 0.3, 0.1], [0.9, 0.5, 0.7]], [0.3, 0.7], [[1, 0.2], [0.5, 0.8]], 0.4),
        ([[0.0], [1.0]], [0.9, 0.1], None, 0.5),
        ([[0.5, 0.5], [0.6, 0.4]], None, [[1, 1], [0, 1]], 0.3),  # "always choose 1"
        ([[0.1, 0.9], [0.9, 0.1]], [0.5, 0.5], [[-1, 0], [0, -2]], 0.7),  # perverse R
    ],
)
def test_monte_carlo_agrees_with_closed_form_for_two_tokens(tokens, prior, reward, sigma) -> None:
    game = theory.Game.create(tokens, prior, reward, sigma)
    estimate = theory.monte_carlo(game, 200_000, np.random.default_rng(3))
    exact = theory.exact_expected_reward(game)
    assert abs(estimate.expected_reward - exact) < 4 * estimate.stderr + 1e-9


def test_grid_integral_agrees_with_monte_carlo_for_three_tokens() -> None:
    game = theory.Game.create(
        [[0.2, 0.3, 0.1], [0.9, 0.5, 0.7], [0.1, 0.9, 0.4]],
        [0.3, 0.5, 0.2],
        [[1, 0.2, 0], [0.5, 0.8, 0], [0, 0.3, 1]],
        0.4,
    )
    estimate = theory.monte_carlo(game, 200_000, np.random.default_rng(5))
    exact = theory.exact_expected_reward(game, grid_step=0.02)
    assert abs(estimate.expected_reward - exact) < 4 * estimate.stderr + 1e-3


def test_identical_tokens_leave_the_listener_with_its_prior() -> None:
    game = theory.Game.create([[0.5, 0.5]] * 3, [0.2, 0.5, 0.3], sigma=0.5)
    assert theory.exact_expected_reward(game) == pytest.approx(0.5)


def test_exact_value_refused_when_tokens_span_three_dimensions() -> None:
    game = theory.Game.create(np.eye(4), sigma=0.5)
    assert not theory.has_exact_value(game)
    with pytest.raises(ValueError, match="Monte Carlo"):
        theory.exact_expected_reward(game)


def test_appendix_values_reproduced_within_a_hundredth() -> None:
    report = theory.appendix_report(theory.MonteCarloConfig(trials=100_000, seed=0))
    assert report["sigma_is"] == "standard deviation"
    for case in report["cases"]:
        for label in ("one_hot", "alternative"):
            assert case[label]["expected_reward"] == pytest.approx(case["paper"][label], abs=0.01)
            assert case[label]["exact"] == pytest.approx(case["paper"][label], abs=0.01)
        assert case["alternative"]["exact"] > case["one_hot"]["exact"] + 0.03


def test_variance_reading_does_not_reproduce_the_appendix() -> None:
    # sigma^2 = 0.5 (a variance) gives 0.83 for one-hot, far from the paper's 0.91.
    game = theory.Game.create(np.eye(3), reward=R_BLOCK, sigma=math.sqrt(0.5))
    assert theory.exact_expected_reward(game) < 0.85


def test_one_hot_is_a_kkt_point_for_identity_reward_and_uniform_prior() -> None:
    grad = theory.surrogate_gradient(theory.Game.create(np.eye(3)), 20_000, 0.05, seed=0)
    assert np.all(np.diag(grad) > 0)  # entries at 1 want to grow: blocked by the cube
    assert np.all(grad[~np.eye(3, dtype=bool)] < 0)  # entries at 0 want to shrink: blocked


def test_one_hot_is_not_a_kkt_point_for_the_block_reward() -> None:
    grad = theory.surrogate_gradient(theory.Game.create(np.eye(3), reward=R_BLOCK), 20_000, 0.05, 0)
    assert grad[0, 1] > 0 and grad[1, 0] > 0  # tokens 0 and 1 want to merge


def test_gradients_reach_every_token_entry() -> None:
    tokens = np.random.default_rng(0).random((4, 3))
    grad = theory.surrogate_gradient(theory.Game.create(tokens), 512, 0.05, seed=1)
    assert grad.shape == (4, 3) and np.all(np.isfinite(grad)) and np.all(grad != 0)


FAST = theory.OptimizeConfig(steps=60, samples=256, eval_every=10, eval_samples=2048)


def test_optimization_stays_at_one_hot_for_the_textbook_case() -> None:
    result = theory.optimize(theory.Game.create(np.eye(3)), FAST, seed=0)
    np.testing.assert_allclose(result.tokens, np.eye(3), atol=1e-9)
    assert result.best_score == result.initial_score


@pytest.mark.parametrize(("prior", "reward"), [(None, R_BLOCK), (SKEWED, None)])
def test_optimization_beats_one_hot_otherwise(prior, reward) -> None:
    game = theory.Game.create(np.eye(3), prior, reward, 0.5)
    config = theory.OptimizeConfig(steps=150, samples=256, eval_every=10, eval_samples=2048)
    result = theory.optimize(game, config, seed=0)
    found = theory.Game(result.tokens, game.prior, game.reward, game.sigma)
    assert theory.exact_expected_reward(found) > theory.exact_expected_reward(game) + 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_optimization_never_decreases_the_checkpoint_score(seed: int) -> None:
    start = theory.initial_tokens("random", 4, 2, seed)
    result = theory.optimize(theory.Game.create(start, sigma=0.3), FAST, seed)
    assert result.best_score >= result.initial_score
    scores = [score for _, score in result.history]
    assert result.best_score == max(scores)
    assert result.tokens.min() >= 0.0 and result.tokens.max() <= 1.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tokens": [[1.2, 0.0], [0.0, 1.0]]}, "unit cube"),
        ({"tokens": [[-0.1, 0.0], [0.0, 1.0]]}, "unit cube"),
        ({"tokens": [[1.0, 0.0], [0.0, 1.0]], "prior": [0.5, 0.6]}, "sum to 1"),
        ({"tokens": [[1.0, 0.0], [0.0, 1.0]], "prior": [1.5, -0.5]}, "non-negative"),
        ({"tokens": [[1.0, 0.0], [0.0, 1.0]], "prior": [1.0]}, "one entry per token"),
        ({"tokens": [[1.0, 0.0], [0.0, 1.0]], "reward": np.eye(3)}, r"reward must be \(2, 2\)"),
        ({"tokens": [[1.0, 0.0], [0.0, 1.0]], "sigma": 0.0}, "sigma must be a positive"),
        ({"tokens": [1.0, 0.0]}, "tokens must be a matrix"),
        ({"tokens": [[1.0, 0.0], [0.0]]}, "tokens must be a matrix"),
    ],
)
def test_bad_games_are_refused_with_clear_messages(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        theory.Game.create(**kwargs)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"prior": [1.0]}, "tokens: field required"),
        ({"tokens": [[0.0]], "noise": 1}, "noise: unexpected keyword argument"),
        ({"tokens": [[0.0]], "trials": 1.5}, "trials: input should be a valid integer"),
        ({"tokens": [[0.0]], "trials": True}, "trials: input should be a valid integer"),
        ({"tokens": [[0.0]], "trials": 1}, "trials: input should be greater than or equal to 2"),
        ({"tokens": [[0.0]], "sigma": 0}, "sigma: input should be greater than 0"),
        ({"tokens": [[0.0]], "seed": -1}, "seed: input should be greater than or equal to 0"),
        ({"tokens": [[0.0, 1.5]]}, "tokens must lie in the unit cube"),
        ({"tokens": [[0.0], [1.0]], "prior": [0.5, 0.6]}, "prior must sum to 1"),
        ([[0.0]], "the spec must be a JSON object"),
    ],
)
def test_bad_specs_are_refused_in_one_sentence(spec: object, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        theory.parse_spec(spec)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


def test_a_spec_reads_json_defaults() -> None:
    spec = theory.parse_spec({"tokens": [[0, 0], [1, 1]]})
    assert (spec.sigma, spec.trials, spec.seed) == (0.5, 100_000, 0)
    game = spec.game()
    np.testing.assert_array_equal(game.prior, [0.5, 0.5])
    np.testing.assert_array_equal(game.reward, np.eye(2))


@pytest.mark.parametrize(
    ("values", "message"),
    [({"steps": -1}, "steps"), ({"temperature": 0.0}, "temperature"), ({"samples": 0}, "samples")],
)
def test_optimize_settings_are_validated(values: dict[str, float], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build(theory.OptimizeConfig, **values)


def test_cli_simulate_prints_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = {"tokens": R_BLOCK, "reward": R_BLOCK, "sigma": 0.5, "trials": 20_000, "seed": 0}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    assert cli.main(["theory", "simulate", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"expected_reward", "stderr", "exact"}
    assert out["expected_reward"] == pytest.approx(0.96, abs=0.01)


def test_cli_simulate_defaults_to_uniform_prior_and_identity(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"tokens": [[0, 0], [1, 1]], "trials": 1000}))
    assert cli.main(["theory", "simulate", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["exact"] == pytest.approx(1 - ndtr(-math.sqrt(2) / 1.0), abs=1e-6)


def test_cli_rejects_bad_spec(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"tokens": [[0.5, 2.0]]}))
    assert cli.main(["theory", "simulate", str(path)]) == 2
    assert "unit cube" in capsys.readouterr().err
    path.write_text("{not json")
    assert cli.main(["theory", "simulate", str(path)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert cli.main(["theory", "simulate", str(tmp_path / "missing.json")]) == 2


def test_cli_appendix(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["theory", "appendix", "--trials", "2000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [case["paper"] for case in out["cases"]] == [
        {"one_hot": 0.91, "alternative": 0.96},
        {"one_hot": 0.92, "alternative": 0.96},
    ]


def test_cli_optimize(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["theory", "optimize", "--reward", json.dumps(R_BLOCK), "--init", "one-hot"]
    assert cli.main([*argv, "--steps", "40", "--samples", "256", "--trials", "2000"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.asarray(out["tokens"]).shape == (3, 3)
    assert out["exact"] > out["one_hot"]["exact"]


def test_cli_optimize_rejects_bad_flags(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["theory", "optimize", "--prior", "[0.5, 0.6, 0.2]", "--steps", "1"]) == 2
    assert "sum to 1" in capsys.readouterr().err
    assert cli.main(["theory", "optimize", "--reward", "[[1, 0]", "--steps", "1"]) == 2
    assert "must be JSON" in capsys.readouterr().err
    assert cli.main(["theory", "optimize", "--z", "4", "--c", "2", "--init", "one-hot"]) == 2
    assert "z <= c" in capsys.readouterr().err
    assert cli.main(["theory", "optimize", "--init", "[[0.5, 0.5]]"]) == 2
    assert "init must be (3, 3)" in capsys.readouterr().err
    assert cli.main(["theory", "optimize", "--init", "ones"]) == 2
    assert "--init must be JSON" in capsys.readouterr().err
    assert cli.main(["theory", "optimize", "--temperature", "0"]) == 2
    assert "temperature: input should be greater than 0" in capsys.readouterr().err
    assert cli.main(["theory", "appendix", "--sigma", "-1"]) == 2
    assert "sigma: input should be greater than 0" in capsys.readouterr().err
