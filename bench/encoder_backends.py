"""MiniLM's backends side by side: embedding error, token drift, listener choices, speed.

On the 200 human-written captions of ``bench/data`` (``captions-tune.csv`` and
``captions-test.csv``), for each backend of ``agents.language.EncoderConfig`` (``onnx``,
``onnx-int8``, ``torch``) against ``SentenceTransformer.encode`` itself:

- the largest difference of the 384-D embeddings;
- the 3-D token distance after the committed language PCA (median, p95, max), beside the
  tokens' spread (mean distance from their centroid) for scale;
- a committed team's listener choices: each caption's class image against an image of
  another class (``--trials`` pairs a caption, test split, seeded), how often the choice
  agrees with the choice on the library's tokens, and the accuracy;
- captions/s at batches of 1, 16 and 64 on ``--threads`` threads, the backends alternating
  for ``--rounds`` rounds (median).

    .venv/bin/python bench/encoder_backends.py [--team teams/proto-bert-direct-all-s0] \\
        [--trials 5] [--threads 1] [--seconds 1] [--rounds 3]

The ONNX exports are made (or reused) in ``<data dir>/onnx``, as the service does.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from agents import data, evaluation, features, language, team  # noqa: E402

BACKENDS = ("onnx", "onnx-int8", "torch")
LIBRARY = "SentenceTransformer.encode"
CAPTION_FILES = ("captions-tune.csv", "captions-test.csv")


def human_captions() -> tuple[list[str], np.ndarray]:
    """The captions and their (n,) class indices."""
    texts, classes = [], []
    for name in CAPTION_FILES:
        for cls, captions in evaluation.load_captions(REPO / "bench" / "data" / name).items():
            texts += captions
            classes += [cls] * len(captions)
    return texts, np.asarray(classes)


def trials(
    classes: np.ndarray, labels: np.ndarray, per_caption: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(caption index (k,), candidate test-image rows (k, 2), the target's slot (k,)): each
    caption's class image against another class's, in random order."""
    rng = np.random.default_rng(seed)
    rows, pairs, slots = [], [], []
    for i, cls in enumerate(classes):
        for _ in range(per_caption):
            target = rng.choice(np.flatnonzero(labels == cls))
            other = rng.choice(np.flatnonzero(labels != cls))
            slot = int(rng.integers(2))
            pairs.append([target, other] if slot == 0 else [other, target])
            rows.append(i)
            slots.append(slot)
    return np.asarray(rows), np.asarray(pairs), np.asarray(slots)


def rate(
    encode: Callable[[list[str]], object], texts: list[str], batch: int, seconds: float
) -> float:
    """Captions/s of ``encode`` on batches of ``batch`` of ``texts`` (cycled)."""
    batches = [texts[i : i + batch] for i in range(0, len(texts) - batch + 1, batch)]
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        encode(batches[(done // batch) % len(batches)])
        done += batch
    return done / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--team", default="teams/proto-bert-direct-all-s0")
    parser.add_argument("--trials", type=int, default=5, help="candidate pairs per caption")
    parser.add_argument("--threads", type=int, default=1, help="torch and ONNX Runtime threads")
    parser.add_argument("--seconds", type=float, default=1.0, help="per speed measurement")
    parser.add_argument("--rounds", type=int, default=3, help="alternating speed rounds")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(args.threads)
    print(f"load: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; {args.threads} thread(s)")
    texts, classes = human_captions()
    words = [len(t.split()) for t in texts]
    print(f"{len(texts)} captions of {min(words)}-{max(words)} words; data dir {data.data_dir()}")
    torch_encoder = language.SentenceEncoder(language.EncoderConfig(backend="torch"))
    encoders = {LIBRARY: torch_encoder.library_encode}
    for backend in BACKENDS:
        encoder = language.SentenceEncoder(
            language.EncoderConfig(backend=backend, threads=args.threads)  # type: ignore[arg-type]
        )
        encoder.__dict__["model"] = torch_encoder.model  # one torch model, if an export needs it
        if encoder.load() != backend:
            print(f"{backend}: unavailable, {encoder.backend} runs instead (see the log)")
            continue
        encoders[backend] = encoder.encode
    pca = language.load_embedder("bert", encoder=torch_encoder)
    listener = team.load_team(args.team)
    images = features.load_features()
    rows, pairs, answer = trials(classes, images.test_labels, args.trials)
    candidates = images.test[pairs]  # (k, 2, 10)
    reference = encoders[LIBRARY](texts)  # (n, 384)
    ref_tokens = features.project(reference, pca.mean, pca.components)  # (n, 3)
    spread = float(np.linalg.norm(ref_tokens - ref_tokens.mean(0), axis=1).mean())
    choices = {}
    print(f"\ntoken spread (mean distance from the centroid): {spread:.3f}")
    print(f"listener {args.team}: {len(rows)} trials ({args.trials} pairs a caption)")
    for name, encode in encoders.items():
        vectors = encode(texts)
        tokens = features.project(vectors, pca.mean, pca.components)
        drift = np.linalg.norm(tokens - ref_tokens, axis=1)
        probs = np.asarray(listener.listen(listener.language_messages(tokens[rows]), candidates))
        choices[name] = probs.argmax(axis=1)
        agree = float((choices[name] == choices[LIBRARY]).mean())
        print(
            f"  {name:27s} max |embedding diff| {np.abs(vectors - reference).max():.1e}; token "
            f"distance median {np.median(drift):.1e}, p95 {np.percentile(drift, 95):.1e}, max "
            f"{drift.max():.1e}; choices agree {agree:.1%}; accuracy "
            f"{(choices[name] == answer).mean():.1%}"
        )
    speeds: dict[tuple[str, int], list[float]] = {}
    for _ in range(args.rounds):
        for batch in (1, 16, 64):
            for name, encode in encoders.items():
                speeds.setdefault((name, batch), []).append(
                    rate(encode, texts, batch, args.seconds)
                )
    print(f"\ncaptions/s, median of {args.rounds} alternating rounds:")
    for name in encoders:
        medians = {b: float(np.median(speeds[name, b])) for b in (1, 16, 64)}
        library = {b: float(np.median(speeds[LIBRARY, b])) for b in (1, 16, 64)}
        line = ", ".join(
            f"batch {b}: {medians[b]:.0f} ({medians[b] / library[b]:.2f} x)" for b in medians
        )
        print(f"  {name:27s} {line}")
    print(f"load: {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
