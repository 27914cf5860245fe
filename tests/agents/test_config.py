"""agents.config: declared settings become validated configs, CLI flags and one-sentence errors."""

from __future__ import annotations

import argparse
import dataclasses
import pickle
from typing import Annotated, Literal

import pytest
from pydantic import Field, ValidationError, model_validator

from agents.config import add_flags, as_json, build, from_args, parse_options, settings
from agents.errors import ConfigError


@settings
class Demo:
    seeds: Annotated[int, Field(ge=1)] = 5
    """Teams per holdout."""
    kind: Literal["a", "b"] = "a"
    """Which kind."""
    rows: tuple[str, ...] = ("x", "y")
    """Rows to run."""
    scale: float | None = None
    """A scale, or none."""
    save: bool = False
    """Save things."""

    @model_validator(mode="after")
    def _b_takes_few_seeds(self) -> Demo:
        if self.kind == "b" and self.seeds > 3:
            raise ValueError("kind b takes at most 3 seeds")
        return self


def test_configs_are_frozen_dataclasses_that_pickle() -> None:
    demo = Demo()
    assert dataclasses.asdict(demo)["rows"] == ("x", "y")
    assert as_json(demo)["rows"] == ["x", "y"]
    assert dataclasses.replace(demo, seeds=2).seeds == 2
    assert pickle.loads(pickle.dumps(demo)) == demo
    with pytest.raises(dataclasses.FrozenInstanceError):
        demo.seeds = 3  # type: ignore[misc]


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"seeds": 0}, "seeds: input should be greater than or equal to 1 (got 0)"),
        ({"kind": "c"}, "kind: input should be 'a' or 'b' (got 'c')"),
        ({"kind": "b"}, "kind b takes at most 3 seeds"),
        ({"bogus": 1}, "bogus: unexpected keyword argument"),
    ],
)
def test_build_reports_a_user_error_as_one_sentence(values: dict, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        build(Demo, **values)
    assert str(caught.value).startswith(message)
    assert "\n" not in str(caught.value)


def test_code_that_builds_a_bad_config_gets_the_validation_error() -> None:
    with pytest.raises(ValidationError):
        Demo(seeds=0)


def test_flags_come_from_the_fields() -> None:
    parser = argparse.ArgumentParser()
    add_flags(parser, Demo)
    assert "Teams per holdout. (default: 5)" in " ".join(parser.format_help().split())
    args = parser.parse_args(["--seeds", "3", "--rows", "p,q", "--scale", "none", "--save"])
    assert from_args(Demo, args) == Demo(seeds=3, rows=("p", "q"), scale=None, save=True)
    assert from_args(Demo, parser.parse_args([]), base=Demo(seeds=2)) == Demo(seeds=2)
    with pytest.raises(SystemExit) as caught:
        parser.parse_args(["--seeds", "zero"])
    assert caught.value.code == 2


def test_key_value_options() -> None:
    assert parse_options(Demo, ["seeds=2", "kind=b", "scale=0.5"], "--demo") == {
        "seeds": 2,
        "kind": "b",
        "scale": 0.5,
    }
    with pytest.raises(ConfigError, match="--demo takes KEY=VALUE with KEY one of seeds"):
        parse_options(Demo, ["speed=2"], "--demo")
    with pytest.raises(ConfigError, match="seeds: input should be a valid integer"):
        parse_options(Demo, ["seeds=many"], "--demo")
