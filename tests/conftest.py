"""Shared fixtures: tiny CIFAR-10 archives in both formats, made fresh for each test."""

from __future__ import annotations

import io
import pickle
import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from agents import data

PER_CLASS = {"train": 3, "test": 2}


def make_images(split: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random 32x32 images, class-major: (n, 32, 32, 3) uint8 and (n,) labels."""
    rng = np.random.default_rng(seed + (split == "test"))
    count = PER_CLASS[split]
    labels = np.repeat(np.arange(len(data.CLASSES), dtype=np.uint8), count)
    return rng.integers(0, 256, (len(labels), 32, 32, 3), dtype=np.uint8), labels


def _add(tar: tarfile.TarFile, name: str, payload: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(payload)
    tar.addfile(info, io.BytesIO(payload))


def png_bytes(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")  # lossless, so pixels round-trip
    return buffer.getvalue()


@pytest.fixture
def image_tree_tarball(tmp_path: Path) -> Callable[..., Path]:
    """Write ``<split>/<class>/NNNN.png`` files into a .tar.gz; returns its path."""

    def make(extra: dict[str, bytes] | None = None, name: str = "tree.tar.gz") -> Path:
        path = tmp_path / name
        with tarfile.open(path, "w:gz") as tar:
            for split in data.SPLITS:
                images, labels = make_images(split)
                counters = dict.fromkeys(data.CLASSES, 0)
                for image, label in zip(images, labels):
                    cls = data.CLASSES[label]
                    _add(tar, f"cifar/{split}/{cls}/{counters[cls]:04d}.png", png_bytes(image))
                    counters[cls] += 1
            for member, payload in (extra or {}).items():
                _add(tar, member, payload)
        return path

    return make


def _interleaved(labels: np.ndarray) -> np.ndarray:
    """Row order that round-robins over classes, each class keeping its own order."""
    within = np.concatenate([np.arange((labels == c).sum()) for c in np.unique(labels)])
    return np.lexsort((labels, within))


@pytest.fixture
def official_archive(tmp_path: Path) -> Callable[..., Path]:
    """Write a tiny archive in the official python format (pickled batches)."""

    def make(drop: str | None = None) -> Path:
        path = tmp_path / "cifar-10-python.tar.gz"
        train_images, train_labels = make_images("train")
        test_images, test_labels = make_images("test")
        # The official files interleave the classes; keep each class's own order.
        order = _interleaved(train_labels)
        batches = {f"data_batch_{i + 1}": rows for i, rows in enumerate(np.array_split(order, 5))}
        with tarfile.open(path, "w:gz") as tar:
            for name, rows in batches.items():
                if name == drop:
                    continue
                payload = {
                    b"data": train_images[rows].transpose(0, 3, 1, 2).reshape(len(rows), -1),
                    b"labels": train_labels[rows].tolist(),
                }
                _add(tar, f"cifar-10-batches-py/{name}", pickle.dumps(payload))
            test_order = _interleaved(test_labels)
            payload = {
                b"data": test_images[test_order].transpose(0, 3, 1, 2).reshape(len(test_order), -1),
                b"labels": test_labels[test_order].tolist(),
            }
            _add(tar, "cifar-10-batches-py/test_batch", pickle.dumps(payload))
        return path

    return make


@pytest.fixture
def tiny_images() -> Callable[[str], tuple[np.ndarray, np.ndarray]]:
    """The images and labels the archive fixtures write, for comparisons."""
    return make_images
