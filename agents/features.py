"""Image features: a ResNet-9-style CIFAR-10 classifier and a 10-D PCA of its features.

The paper trains SimpleDLA for 200 epochs on a GPU; on two CPU cores we train a
narrow ResNet-9 (the DAWNBench recipe: one-cycle SGD with Nesterov momentum, label
smoothing, random crop and flip) and use its penultimate layer (global max pool,
``8 * width`` dims) as the feature extractor. PCA to 10-D is fitted on the whole
training set, as in the paper.

Artifacts (under the models directory):
    features/classifier   the CNN's weights
    features/pca          mean (d,), components (10, d)
    features/cifar10      10-D features of every cached image, train (50000, 10), test (10000, 10)
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from pydantic import Field, model_validator
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from agents import data, registry
from agents.config import settings

log = logging.getLogger(__name__)

MEAN = (0.4914, 0.4822, 0.4465)
STD = (0.2470, 0.2435, 0.2616)


@settings
class FeatureConfig:
    """How the feature extractor is trained."""

    width: Annotated[int, Field(ge=1)] = 32
    """Channels of the first block; the blocks have width, 2w, 4w, 8w (ResNet-9 uses 64)."""
    epochs: Annotated[int, Field(ge=1)] = 24
    """Training epochs (one-cycle schedule over all of them)."""
    batch_size: Annotated[int, Field(ge=1)] = 512
    """Training batch size."""
    lr: Annotated[float, Field(gt=0)] = 0.2
    """Peak learning rate of the one-cycle schedule (SGD, Nesterov momentum 0.9)."""
    warmup_fraction: Annotated[float, Field(ge=0, le=1)] = 0.25
    """Fraction of training spent ramping the learning rate up linearly."""
    weight_decay: Annotated[float, Field(ge=0)] = 5e-4
    """L2 weight decay, as in the paper's SGD recipe."""
    label_smoothing: Annotated[float, Field(ge=0, lt=1)] = 0.2
    """Cross-entropy label smoothing."""
    pca_dims: Annotated[int, Field(ge=1)] = 10
    """Dimensions kept by the PCA (the paper's 10)."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Seed for initialization, shuffling and augmentation."""
    threads: Annotated[int, Field(ge=0)] = 0
    """Torch CPU threads; 0 keeps torch's default (all cores)."""

    @model_validator(mode="after")
    def _pca_fits_the_features(self) -> FeatureConfig:
        if self.pca_dims > 8 * self.width:
            raise ValueError(
                f"pca_dims ({self.pca_dims}) cannot exceed the {8 * self.width} feature "
                f"dimensions of width {self.width}"
            )
        return self


def _conv_bn(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU()
    )


class _Residual(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(_conv_bn(channels, channels), _conv_bn(channels, channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class ResNet9(nn.Module):
    """ResNet-9 (Page, 2018) at a configurable width; ``features`` is the penultimate layer."""

    def __init__(self, width: int = 16, classes: int = 10) -> None:
        super().__init__()
        w = width
        self.body = nn.Sequential(
            _conv_bn(3, w),
            _conv_bn(w, 2 * w),
            nn.MaxPool2d(2),
            _Residual(2 * w),
            _conv_bn(2 * w, 4 * w),
            nn.MaxPool2d(2),
            _conv_bn(4 * w, 8 * w),
            nn.MaxPool2d(2),
            _Residual(8 * w),
            nn.AdaptiveMaxPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Linear(8 * w, classes, bias=False)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(batch, 3, 32, 32) normalized images -> (batch, 8 * width)."""
        return self.body(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x)) * 0.125  # Page's logit scaling


def to_input(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(n, 32, 32, 3) uint8 -> normalized float (n, 3, 32, 32), channels_last."""
    x = torch.tensor(np.asarray(images)).permute(0, 3, 1, 2).float().div_(255)
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    std = torch.tensor(STD).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous(memory_format=torch.channels_last)


def augment(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Random crop (reflect-pad 4) and horizontal flip, on a normalized batch."""
    n = x.shape[0]
    padded = F.pad(x, (4, 4, 4, 4), mode="reflect")
    offsets = torch.randint(0, 9, (n,), generator=generator) * 9 + torch.randint(
        0, 9, (n,), generator=generator
    )
    out = torch.empty_like(x)
    for offset in offsets.unique().tolist():  # at most 81 slices per batch
        rows = (offsets == offset).nonzero().squeeze(1)
        dy, dx = divmod(offset, 9)
        out[rows] = padded[rows, :, dy : dy + 32, dx : dx + 32]
    flip = torch.rand(n, generator=generator) < 0.5
    out[flip] = out[flip].flip(3)
    return out.contiguous(memory_format=torch.channels_last)


def _lr_at(step: int, total: int, cfg: FeatureConfig) -> float:
    warm = max(1, int(total * cfg.warmup_fraction))
    if step < warm:
        return cfg.lr * step / warm
    return cfg.lr * max(0.0, (total - step) / max(1, total - warm))


@torch.no_grad()
def evaluate(model: ResNet9, images: np.ndarray, labels: np.ndarray, tta: bool = True) -> float:
    """Test accuracy; with ``tta`` the logits of each image and its mirror are averaged."""
    model.eval()
    correct = 0
    for lo in range(0, len(labels), 1000):
        x = to_input(images[lo : lo + 1000])
        logits = model(x)
        if tta:
            logits = logits + model(x.flip(3))
        correct += int((logits.argmax(1).numpy() == labels[lo : lo + 1000]).sum())
    return correct / len(labels)


@torch.no_grad()
def extract(model: ResNet9, images: np.ndarray, batch: int = 1000) -> np.ndarray:
    """Penultimate-layer features, (n, 8 * width) float32: the mean over each image and its mirror.

    The head is linear, so the classifier's flip-TTA accuracy is exactly its accuracy on
    these features, and an image and its mirror (the same object) get the same features.
    """
    model.eval()
    chunks = []
    for lo in range(0, len(images), batch):
        x = to_input(images[lo : lo + batch])
        chunks.append((model.features(x) + model.features(x.flip(3))) / 2)
    return torch.cat(chunks).numpy().astype(np.float32)


def fit_pca(x: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA by SVD. Returns mean (d,), components (dims, d), explained variance ratio (dims,)."""
    if x.ndim != 2 or x.shape[1] < dims:
        raise ValueError(f"PCA needs (n, d >= {dims}) data, got {x.shape}")
    mean = x.mean(0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    # Fix each component's sign so repeated fits agree.
    signs = np.sign(vt[:dims, np.abs(vt[:dims]).argmax(1)].diagonal())
    components = vt[:dims] * signs[:, None]
    ratio = (s**2 / (s**2).sum())[:dims]
    return mean.astype(np.float32), components.astype(np.float32), ratio.astype(np.float32)


def project(x: np.ndarray, mean: np.ndarray, components: np.ndarray) -> np.ndarray:
    return ((x - mean) @ components.T).astype(np.float32)


Progress = Callable[[str, int, int], None]


def train_classifier(
    cfg: FeatureConfig,
    train: data.Split,
    test: data.Split,
    checkpoint_dir: Path,
    progress: Progress | None = None,
) -> tuple[ResNet9, dict[str, float]]:
    """Train (or resume) the classifier; checkpoints after every epoch.

    Returns: the model and metrics (test accuracy with and without TTA, wall seconds).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)  # initialization only; batches use explicit generators
    model = ResNet9(cfg.width).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    # BatchNorm scales and shifts are not decayed.
    decay = [p for p in model.parameters() if p.ndim > 1]
    no_decay = [p for p in model.parameters() if p.ndim == 1]
    groups: list[dict[str, Any]] = [
        {"params": decay, "weight_decay": cfg.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    optimizer = torch.optim.SGD(
        groups,
        lr=0.0,
        momentum=0.9,
        nesterov=True,
    )
    steps_per_epoch = math.ceil(len(train) / cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    start_epoch, elapsed = _resume(checkpoint_dir, cfg, model, optimizer)
    images = np.asarray(train.images)
    labels = torch.as_tensor(np.asarray(train.labels), dtype=torch.long)
    for epoch in range(start_epoch, cfg.epochs):
        began = time.perf_counter()
        model.train()
        generator = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        order = torch.randperm(len(train), generator=generator)
        for step in range(steps_per_epoch):
            index = order[step * cfg.batch_size : (step + 1) * cfg.batch_size]
            x = augment(to_input(images[index.numpy()]), generator)
            for group in optimizer.param_groups:
                group["lr"] = _lr_at(epoch * steps_per_epoch + step, total, cfg)
            loss = F.cross_entropy(model(x), labels[index], label_smoothing=cfg.label_smoothing)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if progress:
                progress(
                    f"epoch {epoch + 1}/{cfg.epochs} loss {loss.item():.3f}",
                    step + 1,
                    steps_per_epoch,
                )
        elapsed += time.perf_counter() - began
        accuracy = evaluate(model, np.asarray(test.images), np.asarray(test.labels), tta=False)
        log.info("epoch %d: test accuracy %.4f (%.0f s so far)", epoch + 1, accuracy, elapsed)
        _checkpoint(checkpoint_dir, cfg, model, optimizer, epoch + 1, elapsed, accuracy)
    test_images, test_labels = np.asarray(test.images), np.asarray(test.labels)
    metrics = {
        "test_accuracy": evaluate(model, test_images, test_labels, tta=False),
        "test_accuracy_tta": evaluate(model, test_images, test_labels, tta=True),
        "train_seconds": round(elapsed, 1),
        "epochs": cfg.epochs,
    }
    return model, metrics


def _checkpoint(
    folder: Path,
    cfg: FeatureConfig,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    epoch: int,
    elapsed: float,
    accuracy: float,
) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    names = {id(p): n for n, p in model.named_parameters()}
    for group in optimizer.param_groups:
        for param in group["params"]:
            buffer = optimizer.state.get(param, {}).get("momentum_buffer")
            if buffer is not None:
                tensors[f"momentum.{names[id(param)]}"] = buffer
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(folder / "checkpoint.tmp"))
    (folder / "checkpoint.tmp").replace(folder / "checkpoint.safetensors")
    state = {"epoch": epoch, "elapsed": elapsed, "accuracy": accuracy, "config": asdict(cfg)}
    (folder / "state.json").write_text(json.dumps(state, indent=2))


def _resume(
    folder: Path, cfg: FeatureConfig, model: nn.Module, optimizer: torch.optim.Optimizer
) -> tuple[int, float]:
    state_path, weights = folder / "state.json", folder / "checkpoint.safetensors"
    if not state_path.exists() or not weights.exists():
        return 0, 0.0
    state = json.loads(state_path.read_text())
    if state["config"] != asdict(cfg):
        log.warning("checkpoint in %s was made with another config; starting afresh", folder)
        return 0, 0.0
    tensors = load_file(str(weights))
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    params = dict(model.named_parameters())
    for key, value in tensors.items():
        if key.startswith("momentum."):
            optimizer.state[params[key[9:]]]["momentum_buffer"] = value
    log.info("resuming from epoch %d in %s", state["epoch"], folder)
    return int(state["epoch"]), float(state["elapsed"])


def build(
    cfg: FeatureConfig,
    root: Path | None = None,
    models: Path | None = None,
    checkpoint_dir: Path | None = None,
    progress: Progress | None = None,
) -> dict[str, float]:
    """Train the classifier, extract features of every image, fit the PCA, save all three."""
    train, test = data.load_split("train", root), data.load_split("test", root)
    checkpoint_dir = checkpoint_dir or data.data_dir() / "features-build"
    model, metrics = train_classifier(cfg, train, test, checkpoint_dir, progress)
    train_x, test_x = (
        extract(model, np.asarray(train.images)),
        extract(model, np.asarray(test.images)),
    )
    mean, components, ratio = fit_pca(train_x, cfg.pca_dims)
    metrics["pca_explained_variance"] = float(ratio.sum())
    recipe = asdict(cfg)
    registry.save("features", "classifier", dict(model.state_dict()), recipe, metrics, models)
    pca = registry.save(
        "features",
        "pca",
        {"mean": torch.from_numpy(mean), "components": torch.from_numpy(components)},
        recipe,
        {"explained_variance_ratio": ratio.tolist()},
        models,
    )
    registry.save(
        "features",
        "cifar10",
        {
            "train": torch.from_numpy(project(train_x, mean, components)),
            "test": torch.from_numpy(project(test_x, mean, components)),
            "train_labels": torch.from_numpy(np.asarray(train.labels).copy()),
            "test_labels": torch.from_numpy(np.asarray(test.labels).copy()),
        },
        recipe,
        metrics,
        models,
        pca_sha256=pca.sha256,
        data_manifest=json.loads((data.cache_dir(root) / "manifest.json").read_text()),
    )
    return metrics


@dataclass(frozen=True)
class ImageFeatures:
    """The committed 10-D features. ``train`` (50000, 10), ``test`` (10000, 10) float32."""

    train: np.ndarray
    test: np.ndarray
    train_labels: np.ndarray
    test_labels: np.ndarray
    pca_sha256: str

    def split(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name == "train":
            return self.train, self.train_labels
        if name == "test":
            return self.test, self.test_labels
        raise ValueError(f"split must be 'train' or 'test', got {name!r}")


def load_features(models: Path | None = None) -> ImageFeatures:
    """Load the 10-D features; raises ArtifactError naming `protocomm features build`."""
    try:
        meta, tensors = registry.load(
            "features/cifar10", {"train": (-1, -1), "test": (-1, -1)}, models
        )
    except registry.ArtifactError as exc:
        raise registry.ArtifactError(f"{exc}; build them with `protocomm features build`") from exc
    return ImageFeatures(
        train=tensors["train"].numpy(),
        test=tensors["test"].numpy(),
        train_labels=tensors["train_labels"].numpy().astype(np.int64),
        test_labels=tensors["test_labels"].numpy().astype(np.int64),
        pca_sha256=str(meta.extra.get("pca_sha256", "")),
    )
