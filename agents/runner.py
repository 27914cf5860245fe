"""The experiment runner: jobs as data, one resumable CSV row per job, local processes or Ray.

Every sweep of the project (reference-game tables, particle-world tables, benchmark
sweeps) hands :func:`run` a list of jobs, a module-level ``work`` function that turns a
job into an :class:`Outcome` (one CSV row plus the weights to keep), the CSV's columns,
and the settings that must not change while a CSV grows::

    rows = runner.run(jobs, work, Path("runs/zero-shot.csv"), FIELDS, {"trials": 500},
                      ExecutorConfig(executor="ray", address="auto"))

The CSV is resumable: jobs whose key it already holds are skipped, each finished job is
appended (and flushed) at once. It refuses a CSV with other columns, and one whose
settings (recorded next to it in ``<name>.config.json``) differ, so no table mixes two
kinds of team. ``work`` runs with one torch thread in local worker processes or as Ray
tasks of one CPU; weights come back to the driver, which saves them (or, with
``storage``, the workers save them into that shared folder).
"""

from __future__ import annotations

import csv
import functools
import json
import multiprocessing
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal, Protocol, TypeVar

import torch
from pydantic import Field, model_validator
from tqdm import tqdm

from agents import registry
from agents.config import settings
from agents.errors import ConfigError, ProtocommError

RAY_HINT = "pip install 'protocomm[ray]'"


class Keyed(Protocol):
    """A job: any picklable object with a key unique within its sweep."""

    @property
    def key(self) -> str: ...


J = TypeVar("J", bound=Keyed)


@settings
class ExecutorConfig:
    """Where a sweep's jobs run."""

    executor: Literal["local", "ray"] = "local"
    """Where teams train: local worker processes, or a Ray cluster."""
    workers: Annotated[int, Field(ge=1)] = 2
    """Local worker processes (one torch thread each); Ray schedules one team per CPU."""
    address: str | None = None
    """Ray: the cluster to join ("auto", or HOST:PORT); None starts a local one on this machine."""
    storage: Path | None = None
    """Ray: a folder every node can write where workers save team weights; None sends them
    back to the driver."""

    @model_validator(mode="after")
    def _ray_settings_need_ray(self) -> ExecutorConfig:
        if self.executor == "local" and (self.address is not None or self.storage is not None):
            raise ValueError("address and storage apply to the ray executor (--executor ray)")
        return self


LOCAL = ExecutorConfig()
"""The default executor: two local worker processes."""


@dataclass(frozen=True)
class Artifact:
    """Weights a job made, saved with :func:`agents.registry.save` as ``<kind>/<name>``."""

    kind: str
    name: str
    tensors: dict[str, torch.Tensor]
    config: dict[str, Any]
    metrics: dict[str, Any] = field(default_factory=dict)

    def save(self, root: Path | None) -> registry.Artifact:
        """Write it into the models directory ``root`` (None: the default one)."""
        return registry.save(self.kind, self.name, self.tensors, self.config, self.metrics, root)


@dataclass(frozen=True)
class Outcome:
    """What one job produced."""

    row: dict[str, Any]
    """Its CSV row; ``row["key"]`` is the job's key."""
    artifacts: tuple[Artifact, ...] = ()
    """Weights to keep, saved by the driver into its models directory."""


# --- the CSV -------------------------------------------------------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows already in a results CSV (empty if it does not exist)."""
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def config_path(out: Path) -> Path:
    """Where the settings of the CSV ``out`` are recorded."""
    return out.with_suffix(".config.json")


def _has_rows(out: Path) -> bool:
    return out.exists() and out.stat().st_size > 0


def _check_header(out: Path, fields: tuple[str, ...]) -> None:
    """Refuse to append to a CSV whose columns differ (rows would land under wrong headers)."""
    if not _has_rows(out):
        return
    with out.open(newline="") as handle:
        header = tuple(next(csv.reader(handle), []))
    if header != fields:
        raise ConfigError(
            f"{out} has other columns than this version writes; give a new --out or move it"
        )


def _as_json(settings: Mapping[str, Any]) -> dict[str, Any]:
    """Settings as JSON reads them back (tuples as lists), so recorded ones compare equal."""
    normalized: dict[str, Any] = json.loads(json.dumps(dict(settings)))
    return normalized


def _check_settings(out: Path, settings: dict[str, Any]) -> None:
    """Refuse to extend a CSV whose teams were made with other settings: its means would
    mix two kinds of team. A config without recorded settings (written before the runner
    recorded them) has nothing to compare and is rewritten."""
    recorded_path = config_path(out)
    if not _has_rows(out) or not recorded_path.exists():
        return
    recorded = json.loads(recorded_path.read_text()).get("settings")
    if recorded is None:
        return
    differing = sorted(
        key for key in recorded.keys() | settings.keys() if recorded.get(key) != settings.get(key)
    )
    if differing:
        raise ConfigError(
            f"{out} holds results made with other {', '.join(differing)} "
            f"(see {recorded_path.name}); give a new --out or run with the same settings"
        )


def _append(out: Path, fields: tuple[str, ...], row: Mapping[str, Any]) -> None:
    """Append one row (writing the header first into a new CSV), flushed at once."""
    write_header = not _has_rows(out)
    with out.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="raise")
        if write_header:
            writer.writeheader()
        writer.writerow(row)


# --- workers -------------------------------------------------------------------------------


@contextmanager
def _one_thread() -> Iterator[None]:
    """One torch thread while a job runs (parallelism comes from workers; results do not
    depend on how many threads a machine has)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _call(work: Callable[[J], Outcome], storage: Path | None, job: J) -> Outcome:
    """Run one job in a worker; with ``storage`` its artifacts are saved there, not returned."""
    with _one_thread():
        outcome = work(job)
    if storage is None or not outcome.artifacts:
        return outcome
    for artifact in outcome.artifacts:
        artifact.save(storage)
    return replace(outcome, artifacts=())


def _local(todo: list[J], call: Callable[[J], Outcome], workers: int) -> Iterator[Outcome]:
    if workers == 1 or len(todo) <= 1:
        yield from map(call, todo)
        return
    with multiprocessing.get_context("spawn").Pool(min(workers, len(todo))) as pool:
        yield from pool.imap_unordered(call, todo)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(f"the ray executor needs Ray: {RAY_HINT}") from None
    return ray


@contextmanager
def _ray_session(address: str | None) -> Iterator[Any]:
    """Ray, initialized: joins the cluster at ``address`` (None: starts one on this machine
    with its CPUs, even where another runs). Leaves a session the caller opened alone;
    ending one it opened disconnects from a joined cluster and stops one it started."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    try:
        ray.init(address=address or "local")
    except ConnectionError as exc:
        raise ConfigError(
            f"no Ray cluster at {address} ({exc}); start one with `ray start --head`"
        ) from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _ray(
    todo: list[J], work: Callable[[J], Outcome], storage: Path | None, address: str | None
) -> Iterator[Outcome]:
    with _ray_session(address) as ray:
        task = ray.remote(num_cpus=1)(_call)
        pending = [task.remote(work, storage, job) for job in todo]
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                yield _ray_result(ray, ready[0])
        finally:
            for ref in pending:  # a failed or interrupted run leaves no teams training
                ray.cancel(ref)


def _ray_result(ray: Any, ref: Any) -> Outcome:
    try:
        outcome: Outcome = ray.get(ref)
    except ray.exceptions.RayTaskError as exc:
        # A user-fixable error on a worker (say, a missing artifact on that node) reads
        # as its own one sentence; anything else keeps Ray's traceback.
        if isinstance(exc.cause, ProtocommError):
            raise exc.cause from None
        raise
    return outcome


def _outcomes(
    todo: list[J], work: Callable[[J], Outcome], executor: ExecutorConfig
) -> Iterator[Outcome]:
    if executor.executor == "ray":
        return _ray(todo, work, executor.storage, executor.address)
    return _local(todo, functools.partial(_call, work, None), executor.workers)


# --- the run -------------------------------------------------------------------------------


def run(
    jobs: Sequence[J],
    work: Callable[[J], Outcome],
    out: Path,
    fields: Sequence[str],
    settings: Mapping[str, Any],
    executor: ExecutorConfig,
    *,
    describe: Callable[[Mapping[str, Any]], str] | None = None,
    models: Path | None = None,
) -> list[dict[str, str]]:
    """Run the jobs ``out`` does not hold yet, one appended row each; returns the jobs' rows.

    Args:
        jobs: picklable, each with a ``key`` unique among them.
        work: a module-level function (workers import it) from a job to its Outcome.
        out: the CSV; rows whose key it already holds are skipped (resume).
        fields: its columns; a CSV with other columns is refused.
        settings: what every row of ``out`` must share (JSON-able); recorded in
            ``<out>.config.json``, and a CSV recorded with other settings is refused.
        executor: local processes or Ray.
        describe: a line to print for each finished job's row.
        models: where the driver saves the jobs' artifacts (None: the default directory).

    Returns:
        The rows of ``out`` (as read back, so as strings) of every job, in ``jobs`` order.
    """
    columns = tuple(fields)
    recorded = _as_json(settings)
    keys = [job.key for job in jobs]
    wanted = set(keys)
    if len(wanted) != len(keys):
        raise ValueError("jobs must have distinct keys")
    _check_header(out, columns)
    _check_settings(out, recorded)
    done = {row["key"] for row in read_rows(out)}
    todo = [job for job in jobs if job.key not in done]
    out.parent.mkdir(parents=True, exist_ok=True)
    config_path(out).write_text(json.dumps({"settings": recorded}, indent=2) + "\n")
    with tqdm(
        total=len(jobs), initial=len(jobs) - len(todo), desc=out.stem, unit="job",
        file=sys.stderr, disable=None, dynamic_ncols=True,
    ) as bar:  # fmt: skip
        for outcome in _outcomes(todo, work, executor):
            if outcome.row.get("key") not in wanted:
                raise ValueError(f"work returned a row for no job: {outcome.row.get('key')!r}")
            for artifact in outcome.artifacts:
                artifact.save(models)
            _append(out, columns, outcome.row)
            bar.update()
            if describe is not None:
                bar.write(describe(outcome.row), file=sys.stderr)
    by_key = {row["key"]: row for row in read_rows(out)}
    return [by_key[key] for key in keys if key in by_key]
