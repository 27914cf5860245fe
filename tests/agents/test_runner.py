"""The experiment runner on toy jobs: resume, refusals, local processes and Ray."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch

from agents import config, registry, runner
from agents.errors import ConfigError

HERE = Path(__file__).resolve().parent
FIELDS = ("key", "n", "square", "threads", "pid", "on_ray")
SETTINGS = {"trials": 20, "features_sha256": "abc"}
CALLS: list[int] = []
"""The jobs ``square`` ran in this process (in-process runs only)."""


@dataclass(frozen=True)
class Square:
    n: int
    fail: str = ""
    """Raise a ConfigError with this message instead."""

    @property
    def key(self) -> str:
        return f"n{self.n}"


def square(job: Square) -> runner.Outcome:
    """A toy job: one row and one artifact."""
    if job.fail:
        raise ConfigError(job.fail)
    CALLS.append(job.n)
    row = {"key": job.key, "n": job.n, "square": job.n**2}
    ray = sys.modules.get("ray")
    row |= {"threads": torch.get_num_threads(), "pid": os.getpid()}
    row["on_ray"] = ray is not None and ray.is_initialized()  # a Ray worker's session
    weights = {"w": torch.full((2,), float(job.n))}
    artifact = runner.Artifact("toys", f"toy-{job.n}", weights, {"n": job.n}, {"square": job.n**2})
    return runner.Outcome(row, (artifact,))


IN_PROCESS = runner.ExecutorConfig(workers=1)


def run(
    jobs: list[Square], out: Path, models: Path, executor: runner.ExecutorConfig = IN_PROCESS
) -> list[dict[str, str]]:
    return runner.run(jobs, square, out, FIELDS, SETTINGS, executor, models=models)


def test_a_run_resumes_skipping_done_keys_and_returns_rows_in_job_order(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, models = tmp_path / "toys.csv", tmp_path / "models"
    CALLS.clear()
    first = runner.run(
        [Square(1), Square(2)], square, out, FIELDS, SETTINGS, IN_PROCESS,
        describe=lambda row: f"done {row['key']}", models=models,
    )  # fmt: skip
    assert [r["square"] for r in first] == ["1", "4"]
    assert "done n1" in capsys.readouterr().err
    rows = run([Square(3), Square(1), Square(2)], out, models)
    assert CALLS == [1, 2, 3]  # only the new job ran again
    assert [r["key"] for r in rows] == ["n3", "n1", "n2"]
    assert {r["threads"] for r in rows} == {"1"}  # one torch thread per job
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(FIELDS) and len(lines) == 4  # one header
    assert json.loads(runner.config_path(out).read_text()) == {"settings": SETTINGS}
    saved = registry.load("toys/toy-3", root=models)
    assert saved[0].metrics == {"square": 9} and saved[1]["w"].tolist() == [3.0, 3.0]


def test_a_csv_with_other_columns_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "old.csv"
    out.write_text("key,n\nn1,1\n")
    with pytest.raises(ConfigError, match="has other columns than this version writes"):
        run([Square(2)], out, tmp_path / "models")
    assert out.read_text() == "key,n\nn1,1\n"


def test_a_csv_made_with_other_settings_is_refused_naming_them(tmp_path: Path) -> None:
    out, models = tmp_path / "toys.csv", tmp_path / "models"
    run([Square(1)], out, models)
    before = out.read_text()
    for settings, named in (
        ({**SETTINGS, "trials": 30}, "other trials "),
        ({"trials": 30, "captions": "x.csv"}, "other captions, features_sha256, trials "),
    ):
        with pytest.raises(ConfigError, match=named):
            runner.run([Square(2)], square, out, FIELDS, settings, IN_PROCESS, models=models)
    assert out.read_text() == before
    # A config written before settings were recorded has nothing to compare.
    runner.config_path(out).write_text(json.dumps({"trials": 30}))
    assert len(run([Square(2)], out, models)) == 1
    assert json.loads(runner.config_path(out).read_text()) == {"settings": SETTINGS}


def test_local_workers_are_other_processes_and_the_driver_saves_their_artifacts(
    tmp_path: Path,
) -> None:
    out, models = tmp_path / "toys.csv", tmp_path / "models"
    jobs = [Square(n) for n in range(3)]
    rows = run(jobs, out, models, runner.ExecutorConfig(workers=2))
    assert [r["square"] for r in rows] == ["0", "1", "4"]
    assert str(os.getpid()) not in {r["pid"] for r in rows}
    assert {r["on_ray"] for r in rows} == {"False"}
    assert {a.name for a in registry.list_artifacts("toys", models)} == {"toy-0", "toy-1", "toy-2"}


def test_executor_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match="address and storage apply to the ray executor"):
        config.build(runner.ExecutorConfig, address="auto")
    with pytest.raises(ConfigError, match="workers"):
        config.build(runner.ExecutorConfig, workers=0)


def test_the_ray_executor_without_ray_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` sees when it is missing
    with pytest.raises(ConfigError, match=r"pip install 'protocomm\[ray\]'"):
        run([Square(1)], tmp_path / "toys.csv", tmp_path, runner.ExecutorConfig(executor="ray"))


# --- Ray -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Any]:
    """A local Ray cluster of 2 CPUs whose workers can import this module."""
    ray = pytest.importorskip("ray")
    ray.init(
        address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": str(HERE)}},
    )  # fmt: skip
    yield ray
    ray.shutdown()


RAY = runner.ExecutorConfig(executor="ray")


def test_ray_runs_the_jobs_and_the_driver_saves_their_artifacts(
    ray_cluster: Any, tmp_path: Path
) -> None:
    out, models = tmp_path / "toys.csv", tmp_path / "models"
    rows = run([Square(n) for n in range(3)], out, models, RAY)
    assert [(r["key"], r["square"], r["threads"], r["on_ray"]) for r in rows] == [
        ("n0", "0", "1", "True"),
        ("n1", "1", "1", "True"),
        ("n2", "4", "1", "True"),
    ]
    assert str(os.getpid()) not in {r["pid"] for r in rows}
    _, tensors = registry.load("toys/toy-2", root=models)
    assert tensors["w"].tolist() == [2.0, 2.0]
    assert ray_cluster.is_initialized()  # a session the caller opened stays open


def test_ray_workers_save_into_storage_when_given(ray_cluster: Any, tmp_path: Path) -> None:
    out, models, storage = tmp_path / "toys.csv", tmp_path / "models", tmp_path / "shared"
    run([Square(5)], out, models, runner.ExecutorConfig(executor="ray", storage=storage))
    assert registry.list_artifacts(root=models) == []
    assert registry.find("toys/toy-5", storage).metrics == {"square": 25}


def test_a_user_error_on_a_ray_worker_reads_as_its_sentence(
    ray_cluster: Any, tmp_path: Path
) -> None:
    with pytest.raises(ConfigError) as caught:
        run([Square(1, fail="features/cifar10 is missing")], tmp_path / "t.csv", tmp_path, RAY)
    assert str(caught.value) == "features/cifar10 is missing"
