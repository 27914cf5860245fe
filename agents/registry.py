"""Artifacts: safetensors weights plus a JSON config, listed and loaded safely.

Every trained thing lives in its own folder under a models directory::

    models/<kind>/<name>/weights.safetensors
    models/<kind>/<name>/config.json   # kind, tensors' shapes, settings, metrics, sha256

Loading checks the weights' hash and every tensor's shape against the JSON, and
never unpickles anything.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from agents.atomic import replaced_folder
from agents.errors import ArtifactError

WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
FIX_HINT = "run `protocomm models list` to see what is installed"


def models_dir() -> Path:
    """``$PROTOCOMM_MODELS_DIR``, else the repository's committed ``models/`` folder."""
    env = os.environ.get("PROTOCOMM_MODELS_DIR")
    return Path(env).expanduser() if env else Path(__file__).resolve().parent.parent / "models"


@dataclass(frozen=True)
class Artifact:
    """An artifact's metadata as read from its ``config.json``."""

    kind: str
    name: str
    path: Path
    config: dict[str, Any]
    metrics: dict[str, Any]
    tensors: dict[str, list[int]]
    sha256: str
    created: str
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"{self.kind}/{self.name}"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def save(
    kind: str,
    name: str,
    tensors: dict[str, torch.Tensor],
    config: dict[str, Any],
    metrics: dict[str, Any] | None = None,
    root: Path | None = None,
    **extra: Any,
) -> Artifact:
    """Write an artifact atomically (into a staging folder, then swapped in; see agents.atomic).

    Example:
        >>> save("pca", "language", {"mean": torch.zeros(384)}, {"dims": 3})  # doctest: +SKIP
    """
    if not kind or not name or "/" in kind or "/" in name or name.startswith("."):
        raise ArtifactError(f"artifact kind and name must be plain names, got {kind!r}/{name!r}")
    target = (root or models_dir()) / kind / name
    with replaced_folder(target) as staging:
        contiguous = {key: value.detach().contiguous().cpu() for key, value in tensors.items()}
        save_file(contiguous, str(staging / WEIGHTS))
        meta = {
            "kind": kind,
            "name": name,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "config": config,
            "metrics": metrics or {},
            "tensors": {key: list(value.shape) for key, value in contiguous.items()},
            "sha256": _sha256(staging / WEIGHTS),
            **extra,
        }
        (staging / CONFIG).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return read(target)


def read(path: Path) -> Artifact:
    """Read an artifact's metadata (not its weights)."""
    config_path = Path(path) / CONFIG
    try:
        meta = json.loads(config_path.read_text())
    except FileNotFoundError as exc:
        raise ArtifactError(f"{config_path} is missing: {FIX_HINT}") from exc
    except json.JSONDecodeError as exc:
        raise ArtifactError(f"{config_path} is not valid JSON ({exc})") from exc
    known = {"kind", "name", "created", "config", "metrics", "tensors", "sha256"}
    try:
        return Artifact(
            kind=meta["kind"],
            name=meta["name"],
            path=Path(path),
            config=meta["config"],
            metrics=meta["metrics"],
            tensors=meta["tensors"],
            sha256=meta["sha256"],
            created=meta["created"],
            extra={k: v for k, v in meta.items() if k not in known},
        )
    except KeyError as exc:
        raise ArtifactError(f"{config_path} lacks the field {exc}") from exc


def find(artifact_id: str, root: Path | None = None) -> Artifact:
    """Find an artifact by id, ``"<kind>/<name>"``."""
    kind, _, name = artifact_id.partition("/")
    folder = (root or models_dir()) / kind / name
    if not kind or not name or ".." in artifact_id or not (folder / CONFIG).exists():
        raise ArtifactError(f"no artifact {artifact_id!r} in {root or models_dir()}: {FIX_HINT}")
    return read(folder)


def load(
    artifact: Artifact | str,
    expected: dict[str, tuple[int, ...]] | None = None,
    root: Path | None = None,
) -> tuple[Artifact, dict[str, torch.Tensor]]:
    """Load an artifact's tensors, checking the hash and the shapes.

    Args:
        expected: optional shapes the caller needs; ``-1`` matches any size.
    """
    meta = find(artifact, root) if isinstance(artifact, str) else artifact
    weights = meta.path / WEIGHTS
    if not weights.exists():
        raise ArtifactError(f"{weights} is missing: {FIX_HINT}")
    if _sha256(weights) != meta.sha256:
        raise ArtifactError(f"{weights} does not match the hash in its config.json (corrupt?)")
    tensors = load_file(str(weights))
    for key, shape in meta.tensors.items():
        if key not in tensors or list(tensors[key].shape) != list(shape):
            raise ArtifactError(f"{weights}: tensor {key!r} does not have the shape {shape}")
    for key, want in (expected or {}).items():
        got = tuple(tensors[key].shape) if key in tensors else None
        if got is None or len(got) != len(want) or any(w not in (-1, g) for w, g in zip(want, got)):
            raise ArtifactError(f"{meta.id}: tensor {key!r} must have shape {want}, got {got}")
    return meta, tensors


def list_artifacts(kind: str | None = None, root: Path | None = None) -> list[Artifact]:
    """All artifacts under the models directory (optionally of one kind), sorted by id."""
    base = root or models_dir()
    if not base.exists():
        return []
    pattern = f"{kind}/*/{CONFIG}" if kind else f"*/*/{CONFIG}"
    # Hidden folders are saves in progress (agents.atomic's staging), not artifacts.
    folders = [p.parent for p in base.glob(pattern) if not p.parent.name.startswith(".")]
    return sorted((read(folder) for folder in folders), key=lambda a: a.id)
