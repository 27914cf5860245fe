"""The two pools of pictures in each CIFAR-10 split.

- **Public pictures**: the first half of each class's images, in split order. The agent API
  lists and serves them (``/api/v1/images``, ``/images/ID.png``) and accepts their ids.
- **Study pictures**: the other half. Only participants' pages show them, under opaque keys
  and marked bytes, and the API serves them only to experimenters.

So a participant's picture is never a public image whose id (and so its class, and the
study's agents' answers about it) a public client could look up. A fixed rule rather than a
setting: a study's pictures must stay out of the public pool for as long as the study runs.
"""

from __future__ import annotations

import numpy as np


def public_mask(labels: np.ndarray) -> np.ndarray:
    """(n,) bool, True for the public pictures of a split with these (n,) class labels:
    the first half (rounded up) of each class's images in split order."""
    labels = np.asarray(labels)
    public = np.zeros(len(labels), dtype=bool)
    for cls in np.unique(labels):
        (rows,) = np.nonzero(labels == cls)
        public[rows[: (len(rows) + 1) // 2]] = True
    return public
