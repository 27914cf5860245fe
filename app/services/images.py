"""PNG encoding of CIFAR-10 images (no metadata, so nothing but pixels leaves the server)."""

from __future__ import annotations

import hashlib
import hmac
import io

import numpy as np
from PIL import Image

from agents import data
from app.services.resources import Resources

PREVIEW_PER_CLASS = 5


def png_bytes(image: np.ndarray) -> bytes:
    """(32, 32, 3) uint8 -> PNG bytes."""
    if image.shape != (32, 32, 3):
        raise ValueError(f"image must be (32, 32, 3), got {tuple(image.shape)}")
    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(out, format="PNG", optimize=False)
    return out.getvalue()


def preview_key(signing_key: str, image_id: str) -> str:
    """An opaque, stable key for an image shown in MTurk's preview (no database row)."""
    return hmac.new(signing_key.encode(), image_id.encode(), hashlib.sha256).hexdigest()[:20]


def preview_pool(res: Resources, split: str) -> list[str]:
    """The few images a preview may show: the first five of each class."""
    labels = res.split(split).labels
    pool: list[str] = []
    for index in range(len(data.CLASSES)):
        (found,) = np.nonzero(labels == index)
        pool.extend(f"{split}-{int(i):05d}" for i in found[:PREVIEW_PER_CLASS])
    return pool
