"""CIFAR-10: import from the official archive or an image-folder tree, and a cache.

Both sources give the same cache: for each split, ``uint8`` images of shape
``(n, 32, 32, 3)`` and ``uint8`` labels, ordered class-major (all airplanes, then
all automobiles, ...), and within a class in the source's own order. The image at
position ``i`` of split ``s`` has the stable id ``f"{s}-{i:05d}"``; the tarball in
``../shared/data`` names its files ``<split>/<class>/NNNN.jpg`` in that same order.

The cache lives in ``<data dir>/cifar10``; the data dir is ``$PROTOCOMM_DATA_DIR``
or ``~/.local/share/protocomm``. Imports write into a temporary folder and rename it
into place, so a failed import never leaves a half-written cache.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import pickle
import tarfile
import urllib.parse
import urllib.request
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from agents.atomic import replaced_folder
from agents.errors import DataError

log = logging.getLogger(__name__)

CLASSES: tuple[str, ...] = (
    "airplane",
    "automobile",
    "bird",
    "cat",
    "deer",
    "dog",
    "frog",
    "horse",
    "ship",
    "truck",
)
VEHICLES: frozenset[str] = frozenset({"airplane", "automobile", "ship", "truck"})
ANIMALS: frozenset[str] = frozenset(CLASSES) - VEHICLES
SPLITS: tuple[str, ...] = ("train", "test")

OFFICIAL_URL = "https://www.cs.toronto.edu/~kriz/cifar-10-python.tar.gz"
OFFICIAL_MD5 = "c58f30108f718f92721af3b95e74349a"
CACHE_VERSION = 1
FIX_HINT = "run `protocomm data import PATH` (or `protocomm data fetch`) first"


def is_vehicle(class_index: int) -> bool:
    """Whether the class with this index is one of the four vehicle classes."""
    return CLASSES[class_index] in VEHICLES


def data_dir() -> Path:
    """The data directory: ``$PROTOCOMM_DATA_DIR`` or ``~/.local/share/protocomm``."""
    env = os.environ.get("PROTOCOMM_DATA_DIR")
    return Path(env).expanduser() if env else Path.home() / ".local" / "share" / "protocomm"


def cache_dir(root: Path | None = None) -> Path:
    return (root or data_dir()) / "cifar10"


@dataclass(frozen=True)
class Split:
    """One split of the cache. ``images`` (n, 32, 32, 3) uint8, ``labels`` (n,) uint8."""

    name: str
    images: np.ndarray
    labels: np.ndarray

    def image_id(self, index: int) -> str:
        return f"{self.name}-{index:05d}"

    def __len__(self) -> int:
        return len(self.labels)


IMAGE_ID_PATTERN = "^(train|test)-[0-9]{5}$"
"""Image ids as this module writes them: the split and five ASCII digits."""


def parse_image_id(image_id: str) -> tuple[str, int]:
    """``"test-00042"`` -> ``("test", 42)``; raises ValueError for anything else.

    Only ASCII digits: ``int()`` would read ``"test-０００４２"`` as the same image.
    """
    split, _, number = image_id.partition("-")
    if split not in SPLITS or len(number) != 5 or not (number.isascii() and number.isdigit()):
        raise ValueError(
            f"image id must look like 'test-00042' (the split, a hyphen, five ASCII digits), "
            f"got {image_id!r}"
        )
    return split, int(number)


def load_split(split: str, root: Path | None = None) -> Split:
    """Load one split of the cache (memory-mapped). Raises DataError when missing."""
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; expected one of {SPLITS}")
    folder = cache_dir(root)
    images_path, labels_path = folder / f"{split}_images.npy", folder / f"{split}_labels.npy"
    if not images_path.exists() or not labels_path.exists():
        raise DataError(f"CIFAR-10 is not in {folder}: {FIX_HINT}")
    images = np.load(images_path, mmap_mode="r")
    labels = np.load(labels_path)
    return Split(split, images, labels)


def is_imported(root: Path | None = None) -> bool:
    return (cache_dir(root) / "manifest.json").exists()


# --- importing ------------------------------------------------------------------------


def import_path(path: Path, root: Path | None = None) -> dict[str, int]:
    """Import CIFAR-10 from the official archive, an image-folder tarball or a folder.

    Returns: the number of images per split.
    Raises: DataError with a one-sentence message naming the offending file.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path} does not exist")
    if path.is_dir():
        try:
            splits = _read_image_tree(_iter_folder(path), str(path))
        except OSError as exc:
            raise DataError(f"{path}: cannot read {exc.filename} ({exc.strerror})") from exc
        source = "image-folder"
    else:
        try:
            with tarfile.open(path, "r:*") as tar:
                first = next((m.name for m in tar if m.isfile()), "")
            official = "cifar-10-batches-py" in first
            # Stream mode: a gzip archive is read once, front to back.
            with tarfile.open(path, "r|*") as tar:
                if official:
                    splits = _read_official(_iter_tar(tar), str(path))
                else:
                    splits = _read_image_tree(_iter_tar(tar), str(path))
            source = "official" if official else "image-folder"
        except (tarfile.TarError, EOFError, OSError, zlib.error, pickle.UnpicklingError) as exc:
            raise DataError(f"{path} is not a readable CIFAR-10 archive ({exc})") from exc
    _write_cache(splits, root, source=source, origin=str(path))
    return {name: len(labels) for name, (_, labels) in splits.items()}


Arrays = dict[str, tuple[np.ndarray, np.ndarray]]


def _iter_folder(folder: Path) -> Iterator[tuple[str, Callable[[], bytes]]]:
    for file in sorted(folder.rglob("*")):
        if file.is_file():
            yield file.relative_to(folder).as_posix(), file.read_bytes


def _iter_tar(tar: tarfile.TarFile) -> Iterator[tuple[str, Callable[[], bytes]]]:
    for member in tar:
        if member.isfile():
            extracted = tar.extractfile(member)
            if extracted is not None:
                yield member.name, extracted.read


def _read_image_tree(files: Iterator[tuple[str, Callable[[], bytes]]], origin: str) -> Arrays:
    """Read ``<split>/<class>/<n>.<ext>`` files (any leading folders) into arrays."""
    found: dict[str, dict[str, list[tuple[str, np.ndarray]]]] = {s: {} for s in SPLITS}
    for name, read in files:
        parts = name.split("/")
        if len(parts) < 3 or parts[-3] not in SPLITS or parts[-1].startswith("."):
            continue
        split, label, filename = parts[-3], parts[-2], parts[-1]
        if label not in CLASSES:
            raise DataError(f"{origin}: {name} is in an unknown class folder {label!r}")
        found[split].setdefault(label, []).append((filename, _decode(read(), f"{origin}: {name}")))
    arrays: Arrays = {}
    for split, by_class in found.items():
        missing = [c for c in CLASSES if c not in by_class]
        if missing:
            raise DataError(f"{origin} has no {split} images for {', '.join(missing)}")
        images, labels = [], []
        for label_index, label in enumerate(CLASSES):
            for _, image in sorted(by_class[label], key=lambda item: _natural_key(item[0])):
                images.append(image)
                labels.append(label_index)
        arrays[split] = (np.stack(images), np.asarray(labels, dtype=np.uint8))
    return arrays


def _natural_key(filename: str) -> tuple[int, str]:
    stem = filename.rsplit(".", 1)[0]
    return (int(stem), filename) if stem.isdigit() else (-1, filename)


def _decode(data: bytes, where: str) -> np.ndarray:
    try:
        with Image.open(io.BytesIO(data)) as image:
            array = np.asarray(image.convert("RGB"))
    except Exception as exc:  # PIL raises many kinds of errors for broken files
        raise DataError(f"{where} is not a readable image ({exc})") from exc
    if array.shape != (32, 32, 3):
        raise DataError(f"{where} is {array.shape[1]}x{array.shape[0]}, expected 32x32")
    return array


class _ArrayOnlyUnpickler(pickle.Unpickler):
    """The official archive is pickled; allow only what rebuilds plain numpy arrays."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }

    def find_class(self, module: str, name: str) -> object:
        if (module, name) not in self.ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} from the archive")
        return super().find_class(module, name)


def _read_official(files: Iterator[tuple[str, Callable[[], bytes]]], origin: str) -> Arrays:
    batches = {"train": [f"data_batch_{i}" for i in range(1, 6)], "test": ["test_batch"]}
    wanted = {name for names in batches.values() for name in names}
    loaded: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for path, read in files:
        name = path.rsplit("/", 1)[-1]
        if name not in wanted:
            continue
        batch = _ArrayOnlyUnpickler(io.BytesIO(read()), encoding="bytes").load()
        raw = np.asarray(batch[b"data"], dtype=np.uint8)
        if raw.ndim != 2 or raw.shape[1] != 3072:
            raise DataError(f"{origin}: {name} holds images of the wrong size {raw.shape}")
        images = raw.reshape(-1, 3, 32, 32).transpose(0, 2, 3, 1)
        loaded[name] = (images, np.asarray(batch[b"labels"], dtype=np.uint8))
    arrays: Arrays = {}
    for split, names in batches.items():
        missing = [n for n in names if n not in loaded]
        if missing:
            raise DataError(f"{origin} lacks {missing[0]}: not a complete CIFAR-10 archive")
        images = np.concatenate([loaded[n][0] for n in names])
        labels = np.concatenate([loaded[n][1] for n in names])
        if labels.max(initial=0) >= len(CLASSES):
            raise DataError(f"{origin}: {split} labels outside 0..9")
        order = np.argsort(labels, kind="stable")  # class-major, file order within a class
        arrays[split] = (np.ascontiguousarray(images[order]), labels[order])
    return arrays


def _write_cache(arrays: Arrays, root: Path | None, *, source: str, origin: str) -> None:
    target = cache_dir(root)
    with replaced_folder(target) as staging:
        manifest: dict[str, object] = {"version": CACHE_VERSION, "source": source, "origin": origin}
        for split, (images, labels) in arrays.items():
            np.save(staging / f"{split}_images.npy", images)
            np.save(staging / f"{split}_labels.npy", labels)
            manifest[split] = {
                "count": int(len(labels)),
                "sha256": hashlib.sha256(images.tobytes() + labels.tobytes()).hexdigest(),
            }
        (staging / "manifest.json").write_text(json.dumps(manifest, indent=2))
    log.info("CIFAR-10 cache written to %s", target)


# --- fetching -------------------------------------------------------------------------


DOWNLOAD_SCHEMES = ("http", "https", "ftp", "file")
"""What urllib can download from."""


def fetch(
    root: Path | None = None,
    url: str = OFFICIAL_URL,
    md5: str = OFFICIAL_MD5,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, int]:
    """Download the official archive, check its MD5, and import it.

    Args:
        progress: called with (bytes so far, total bytes or 0) while downloading.
    """
    if urllib.parse.urlsplit(url).scheme not in DOWNLOAD_SCHEMES:
        raise DataError(f"cannot download {url!r}: expected an http(s)://, ftp:// or file:// URL")
    downloads = (root or data_dir()) / "downloads"
    downloads.mkdir(parents=True, exist_ok=True)
    archive = downloads / url.rsplit("/", 1)[-1]
    partial = archive.with_suffix(archive.suffix + ".part")
    digest = hashlib.md5()
    try:
        with urllib.request.urlopen(url, timeout=60) as response, partial.open("wb") as out:
            total = int(response.headers.get("Content-Length") or 0)
            done = 0
            while chunk := response.read(1 << 20):
                out.write(chunk)
                digest.update(chunk)
                done += len(chunk)
                if progress:
                    progress(done, total)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise DataError(f"could not download {url} ({exc})") from exc
    if digest.hexdigest() != md5:
        partial.unlink(missing_ok=True)
        raise DataError(f"{url} has checksum {digest.hexdigest()}, expected {md5}: download again")
    partial.rename(archive)
    return import_path(archive, root)
