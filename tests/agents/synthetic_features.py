"""Class-clustered stand-ins for the 10-D CIFAR-10 features, shared by the agents tests."""

from __future__ import annotations

import numpy as np


def clustered(n: int = 2000, seed: int = 0, scale: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 10) float32 features around one random centroid per class, and (n,) labels.

    ``scale`` 3 puts them on the real features' scale (std about 5); 1 keeps unit noise.
    """
    rng = np.random.default_rng(seed)
    labels = np.arange(n) % 10
    centroids = rng.normal(size=(10, 10)) * 2
    return ((centroids[labels] + rng.normal(size=(n, 10))) * scale).astype(np.float32), labels
