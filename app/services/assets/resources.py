"""What the service loads at start: CIFAR-10, the 10-D image features, teams, the embedder.

Anything missing is recorded with the command that fixes it, so the server starts on
a fresh machine and says (log, /health, pages) what to run. One ``Resources`` object
hangs on ``app.state``; nothing here is a module global.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from agents import data, registry
from app.config import Settings
from app.services.assets import pools
from app.services.assets.batching import BatchingConfig, EncodeBatcher
from app.services.assets.lru import LruCache
from app.services.errors import NotFound, Unavailable

if TYPE_CHECKING:  # torch loads only with the embedder
    from agents.language import Readability

log = logging.getLogger(__name__)

TEAMS_FIX = (
    "protocomm train --human-study --seed N (token studies); "
    "protocomm train --method proto-bert --holdout ANIMAL VEHICLE (listener API)"
)


@dataclass(frozen=True)
class Missing:
    """A missing resource: what it is and the command that provides it."""

    what: str
    fix: str
    detail: str = ""


@dataclass(frozen=True)
class BaselineTokens:
    """The Sentence-BERT-PCA baseline: label tokens' first two PCA dims, (10, 2)."""

    tokens: np.ndarray  # (10, 2)
    version: str


class ScoredCaptions:
    """Sentence-BERT tokens for the caption batcher, keeping each text's similarity to the
    agent's words (``Readability.similarity``) from the same encode: a game's message is
    played and checked for meaning, and before this it was encoded twice (about 11 ms of
    CPU each, in the load benchmark's speaker rounds)."""

    def __init__(self, embedder: Any) -> None:
        self.embedder = embedder  # agents.language.BertEmbedder
        # More than the batcher's tokens: a text whose token is cached keeps its similarity.
        self._similarity: LruCache[str, float] = LruCache(2 * BatchingConfig().cache_size)

    def embed(self, texts: list[str]) -> np.ndarray:
        """(n, 3) tokens; called by the batcher's worker thread."""
        tokens, similarity = self.embedder.embed_scored(texts)
        for text, score in zip(texts, similarity, strict=True):
            self._similarity.put(text, float(score))
        return np.asarray(tokens)

    def readability(self, text: str) -> Readability:
        """``text``'s Readability; encodes again only if its similarity was forgotten."""
        known = self._similarity.get(text)
        scores: list[Readability] = self.embedder.readability(
            [text], None if known is None else [known]
        )
        return scores[0]


@dataclass
class Resources:
    """Loaded models and data, plus what could not be loaded."""

    settings: Settings
    splits: dict[str, data.Split] = field(default_factory=dict)
    features: Any = None  # agents.features.ImageFeatures
    teams: dict[str, Any] = field(default_factory=dict)  # team id -> agents.team.Team
    missing: dict[str, Missing] = field(default_factory=dict)
    _embedder: Any = None
    _baseline: BaselineTokens | None = None
    _batcher: EncodeBatcher | None = None
    _captions: ScoredCaptions | None = None
    _public: dict[str, np.ndarray] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    # --- loading ----------------------------------------------------------------------

    @classmethod
    def load(cls, settings: Settings) -> Resources:
        """Load everything that is installed; record what is not (never raises)."""
        res = cls(settings)
        res._load_data()
        res._load_features()
        # On a thread that then ends: a thread that ran torch keeps its own pool of OpenMP
        # threads, and with a second pool alive beside the caption batcher's, libgomp (which
        # then manages more threads than cores) stops spinning for work: encodes here ran a
        # quarter slower.
        loader = threading.Thread(target=res._load_teams, name="load-teams")
        loader.start()
        loader.join()
        if settings.preload_embedder:
            with contextlib.suppress(Unavailable):  # recorded in res.missing
                res.caption_batcher().warm_up()
        for item in res.missing.values():
            log.warning("missing %s: %s (%s)", item.what, item.fix, item.detail)
        return res

    def _load_data(self) -> None:
        for split in data.SPLITS:
            try:
                self.splits[split] = data.load_split(split, self.settings.data_dir)
            except data.DataError as exc:
                self.missing["data"] = Missing(
                    "CIFAR-10 images",
                    "protocomm data import PATH (or protocomm data fetch)",
                    str(exc),
                )

    def _load_features(self) -> None:
        from agents import features

        try:
            self.features = features.load_features(self.settings.models_dir)
        except registry.ArtifactError as exc:
            self.missing["features"] = Missing(
                "10-D image features", "protocomm features build", str(exc)
            )

    def _load_teams(self) -> None:
        """Load every registered team; a broken one is logged and skipped, not fatal."""
        from agents import team as team_module

        models = self.settings.models_dir
        for artifact in registry.list_artifacts(team_module.KIND, models):
            try:
                loaded = team_module.load_team(artifact.id, models)
            except registry.ArtifactError as exc:
                log.error("skipping team %s: %s", artifact.id, exc)
                continue
            self.teams[loaded.id] = loaded
        if not self.teams:
            self.missing["teams"] = Missing(
                "listener teams", TEAMS_FIX, f"no loadable teams in {models / team_module.KIND}"
            )

    # --- access -----------------------------------------------------------------------

    def split(self, name: str) -> data.Split:
        if name not in data.SPLITS:
            raise NotFound(f"unknown split {name!r}; expected one of {', '.join(data.SPLITS)}")
        if name not in self.splits:
            raise Unavailable("CIFAR-10 is not imported: run `protocomm data import PATH`")
        return self.splits[name]

    def public_pictures(self, split: str) -> np.ndarray:
        """(n,) bool: which images of ``split`` are public (``app.services.assets.pools``)."""
        if split not in self._public:
            self._public[split] = pools.public_mask(self.split(split).labels)
        return self._public[split]

    def study_pictures(self, split: str) -> np.ndarray:
        """(n,) bool: which images of ``split`` studies show (the public ones' complement)."""
        return ~self.public_pictures(split)

    def is_public(self, image_id: str) -> bool:
        """Whether the image is a public picture, not one kept for studies."""
        split, index = self._parse(image_id)
        return bool(self.public_pictures(split)[index])

    def image(self, image_id: str) -> np.ndarray:
        """The (32, 32, 3) uint8 image with a stable id like ``test-00042``."""
        split, index = self._parse(image_id)
        images = self.split(split).images
        return np.asarray(images[index])  # (32, 32, 3)

    def image_class(self, image_id: str) -> str:
        split, index = self._parse(image_id)
        return data.CLASSES[int(self.split(split).labels[index])]

    def image_features(self, image_ids: list[str]) -> np.ndarray:
        """The 10-D features of these images, (n, 10) float32."""
        if self.features is None:
            raise Unavailable("the 10-D image features are missing: run `protocomm features build`")
        rows = []
        for image_id in image_ids:
            split, index = self._parse(image_id)
            table, _ = self.features.split(split)
            rows.append(table[index])
        return np.stack(rows).astype(np.float32)  # (n, 10)

    def image_features_table(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        """All (n, 10) features of a split and their (n,) labels."""
        if self.features is None:
            raise Unavailable("the 10-D image features are missing: run `protocomm features build`")
        features, labels = self.features.split(split)
        return np.asarray(features), np.asarray(labels)

    def _parse(self, image_id: str) -> tuple[str, int]:
        try:
            split, index = data.parse_image_id(image_id)
        except ValueError as exc:
            raise NotFound(str(exc)) from exc
        count = (
            len(self.splits[split])
            if split in self.splits
            else 50000
            if split == "train"
            else 10000
        )
        if index >= count:
            raise NotFound(f"no image {image_id!r}: the {split} split has {count} images")
        return split, index

    def team(self, team_id: str) -> Any:
        if team_id not in self.teams:
            known = ", ".join(sorted(self.teams)) or f"none are installed ({TEAMS_FIX})"
            raise NotFound(f"unknown team {team_id!r}; registered teams: {known}")
        return self.teams[team_id]

    def embedder(self) -> Any:
        """The Sentence-BERT + fixed PCA embedder, loaded on first use (thread-safe)."""
        with self._lock:
            if self._embedder is None:
                from agents import language

                try:
                    embedder = language.load_embedder(
                        "bert", self.settings.models_dir, self._sentence_encoder()
                    )
                    assert isinstance(embedder, language.BertEmbedder)
                    backend = embedder.encoder.load()  # now, not mid-request
                    log.info("Sentence-BERT runs on %s", backend)
                except (registry.ArtifactError, language.LanguageError, OSError) as exc:
                    self.missing["language"] = Missing(
                        "language embedder", "protocomm language build", str(exc)
                    )
                    raise Unavailable(f"the language embedder is missing: {exc}") from exc
                self.missing.pop("language", None)
                self._embedder = embedder
            return self._embedder

    def _sentence_encoder(self) -> Any:
        """MiniLM as the settings ask for it (``PROTOCOMM_ENCODER``), its ONNX export cached
        in the data directory, on the worker's share of the cores."""
        from agents import language

        config = language.EncoderConfig(
            backend=self.settings.encoder,
            threads=self.settings.resolved_torch_threads,
            cache_dir=self.settings.data_dir / "onnx",
        )
        return language.SentenceEncoder(config)

    def caption_batcher(self) -> EncodeBatcher:
        """The Sentence-BERT embedder behind a micro-batcher and an LRU cache of captions."""
        embedder = self.embedder()
        with self._lock:
            if self._captions is None or self._captions.embedder is not embedder:
                self._captions = ScoredCaptions(embedder)
                self._batcher = EncodeBatcher(self._captions.embed)
            assert self._batcher is not None
            return self._batcher

    def readability(self, text: str) -> Readability:
        """How readable ``text`` is to MiniLM (``agents.language.Readability``), from the
        encode that makes its token: on the caption batcher's thread, once for both."""
        self.caption_batcher().embed([text])
        assert self._captions is not None
        return self._captions.readability(text)

    def loaded_caption_batcher(self) -> EncodeBatcher | None:
        """The caption batcher if it is ready, without loading anything (for the event loop)."""
        with self._lock:
            return self._batcher

    def language_embedder(self, name: str) -> Any:
        """The embedder a team's lexicon reads: "bert" (loaded once) or "hand" (a table)."""
        if name == "bert":
            return self.embedder()
        from agents import language

        return language.load_embedder(name, self.settings.models_dir)

    def baseline_tokens(self) -> BaselineTokens:
        """The paper's BERT baseline: first 2 PCA dims of each label's token, (10, 2)."""
        from agents import language

        if self._baseline is None:
            embedder = self.embedder()
            tokens = language.label_tokens(embedder)[:, :2].astype(np.float64)  # (10, 2)
            self._baseline = BaselineTokens(tokens, str(embedder.version))
        return self._baseline

    def health(self) -> dict[str, Any]:
        """A JSON-able summary for /health."""
        return {
            "status": "ok" if not self.missing else "degraded",
            "data": sorted(self.splits),
            "features": self.features is not None,
            "teams": sorted(self.teams),
            "embedder": "loaded" if self._embedder is not None else "not loaded yet",
            "encoder": (
                self._embedder.encoder.backend if self._embedder is not None else "not loaded yet"
            ),
            "missing": [
                {"what": m.what, "fix": m.fix, "detail": m.detail} for m in self.missing.values()
            ],
        }
