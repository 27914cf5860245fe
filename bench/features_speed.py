"""Feature-extractor training speed on this machine, and the committed classifier's accuracy.

Prints seconds per epoch (estimated from timed batches) for a few widths and memory
formats, each as a ratio against the default (FeatureConfig.width, channels_last), measured in
this run; then the committed classifier's test accuracy and training wall time.

    .venv/bin/python bench/features_speed.py [--batches 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch.nn import functional as F

from agents import features, registry


def seconds_per_epoch(width: int, channels_last: bool, batches: int) -> float:
    generator = torch.Generator().manual_seed(0)
    model = features.ResNet9(width)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9, nesterov=True)
    images = np.random.default_rng(0).integers(0, 256, (512, 32, 32, 3), dtype=np.uint8)
    labels = torch.randint(0, 10, (512,), generator=generator)
    timings = []
    for step in range(batches + 1):
        began = time.perf_counter()
        x = features.augment(features.to_input(images), generator)
        if not channels_last:
            x = x.contiguous()
        loss = F.cross_entropy(model(x), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step:  # the first batch warms up the allocator
            timings.append(time.perf_counter() - began)
    return float(np.median(timings)) * 98  # 50,000 images / 512 per batch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=8)
    args = parser.parse_args()
    default = features.FeatureConfig().width
    base = seconds_per_epoch(default, True, args.batches)
    print(f"{'setting':32s} {'s/epoch':>8s} {'ratio':>6s}")
    print(f"{f'width {default}, channels_last (default)':32s} {base:8.1f} {1.0:6.2f}")
    for label, width, cl in (
        (f"width {default}, contiguous", default, False),
        ("width 16, channels_last", 16, True),
        ("width 24, channels_last", 24, True),
    ):
        value = seconds_per_epoch(width, cl, args.batches)
        print(f"{label:32s} {value:8.1f} {value / base:6.2f}")
    try:
        meta = registry.find("features/classifier")
    except registry.ArtifactError as exc:
        print(f"no committed classifier: {exc}")
        return
    m = meta.metrics
    print(
        f"committed classifier: width {meta.config['width']}, {m['epochs']} epochs, "
        f"test accuracy {m['test_accuracy']:.4f} ({m['test_accuracy_tta']:.4f} with flip TTA), "
        f"trained in {m['train_seconds'] / 60:.1f} min"
    )


if __name__ == "__main__":
    main()
