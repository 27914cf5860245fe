"""Every map a token study can draw for the committed 2-D teams and the baseline.

The enumeration is bench/map_legibility.py's (loaded from its file, so the benchmark and
the tests measure the same maps), over the repository's committed ``models/teams``.
"""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[2]


@cache
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "map_legibility", REPO / "bench" / "map_legibility.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_DRAWN: dict[tuple[Path, Path], dict[str, list[tuple[bool, str]]]] = {}
"""A test session's drawings, by (models, data) directory: its tests share them."""


def registered_maps(
    embedder: object, data_dir: Path, models_dir: Path = REPO / "models"
) -> dict[str, list[tuple[bool, str]]]:
    """Condition name -> [(attention check?, SVG)], baseline first, then each 2-D team
    (of the committed models unless ``models_dir`` says otherwise)."""
    key = (models_dir, data_dir)
    if key not in _DRAWN:
        _DRAWN[key] = _draw(embedder, data_dir, models_dir)
    return _DRAWN[key]


def _draw(embedder: object, data_dir: Path, models_dir: Path) -> dict[str, list[tuple[bool, str]]]:
    from app.config import Settings
    from app.services import design
    from app.services.assets.resources import Resources

    module = bench()
    settings = Settings(models_dir=models_dir, data_dir=data_dir, preload_embedder=False)
    res = Resources.load(settings)
    res._embedder = embedder  # the session's loaded Sentence-BERT, for the baseline
    study = module.study_for_every_pair()
    maps = {}
    for cond in module.conditions(res):
        source = design.token_source(study, cond, res)
        maps[cond.name] = list(module.maps(source, res, images=3))
    return maps
