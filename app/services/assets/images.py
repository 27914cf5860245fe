"""PNG encoding of CIFAR-10 images (no metadata, so nothing but pixels leaves the server).

The public endpoint serves a dataset image's exact pixels; a participant's trial and
preview images are marked per opaque key (a few pixel values moved by one, invisible),
so their bytes match neither the public image nor any other trial's.
"""

from __future__ import annotations

import hashlib
import hmac
import io

import numpy as np
from PIL import Image

from agents import data
from app.services.assets.resources import Resources

PREVIEW_PER_CLASS = 5
MARKED_VALUES = 8
"""Pixel values (of 3072) that a keyed image changes by one."""


def png_bytes(image: np.ndarray) -> bytes:
    """(32, 32, 3) uint8 -> PNG bytes."""
    if image.shape != (32, 32, 3):
        raise ValueError(f"image must be (32, 32, 3), got {tuple(image.shape)}")
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(out, format="PNG", optimize=False)
    return out.getvalue()


def keyed_png_bytes(image: np.ndarray, key: str) -> bytes:
    """PNG bytes of ``image`` with ``MARKED_VALUES`` values moved by one, chosen by ``key``.

    The same key always gives the same bytes (a cached image stays valid); the bytes differ
    from ``png_bytes(image)`` because at least one pixel value always changes.
    """
    if image.shape != (32, 32, 3):
        raise ValueError(f"image must be (32, 32, 3), got {tuple(image.shape)}")
    seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big")
    rng = np.random.default_rng(seed)
    flat = image.astype(np.int16).reshape(-1)  # a copy: the dataset's array stays as it is
    where = rng.choice(flat.size, size=MARKED_VALUES, replace=False)
    step = rng.choice(np.array([-1, 1]), size=MARKED_VALUES)
    step[flat[where] == 0] = 1
    step[flat[where] == 255] = -1
    flat[where] += step
    return png_bytes(flat.astype(np.uint8).reshape(image.shape))


def preview_key(signing_key: str, slug: str, image_id: str) -> str:
    """An opaque key, stable per study, for an image shown in MTurk's preview (no row)."""
    message = f"{slug}:{image_id}".encode()
    return hmac.new(signing_key.encode(), message, hashlib.sha256).hexdigest()[:20]


def preview_pool(res: Resources, split: str) -> list[str]:
    """The few images a preview may show: the first five public pictures of each class
    (anyone may open a preview, so it shows no study picture)."""
    labels = res.split(split).labels
    public = res.public_pictures(split)
    pool: list[str] = []
    for index in range(len(data.CLASSES)):
        (found,) = np.nonzero((labels == index) & public)
        pool.extend(f"{split}-{int(i):05d}" for i in found[:PREVIEW_PER_CLASS])
    return pool
