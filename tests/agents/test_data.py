"""CIFAR-10 import: both formats give the same cache; bad input is refused cleanly."""

from __future__ import annotations

import hashlib
import http.server
import re
import threading
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from agents import data
from agents.cli import main


def _cache_listing(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*"))


def test_image_tree_and_official_archive_give_the_same_cache(
    tmp_path, image_tree_tarball, official_archive, tiny_images
):
    tree_root, official_root = tmp_path / "a", tmp_path / "b"
    assert data.import_path(image_tree_tarball(), tree_root) == {"train": 30, "test": 20}
    assert data.import_path(official_archive(), official_root) == {"train": 30, "test": 20}
    for split in data.SPLITS:
        a, b = data.load_split(split, tree_root), data.load_split(split, official_root)
        images, labels = tiny_images(split)
        np.testing.assert_array_equal(a.images, images)
        np.testing.assert_array_equal(b.images, images)
        np.testing.assert_array_equal(a.labels, labels)
        np.testing.assert_array_equal(b.labels, labels)
    assert data.load_split("test", tree_root).image_id(7) == "test-00007"


def test_import_from_a_plain_folder(tmp_path, tiny_images):
    from PIL import Image

    folder = tmp_path / "tree"
    for split in data.SPLITS:
        images, labels = tiny_images(split)
        for i, (image, label) in enumerate(zip(images, labels)):
            target = folder / split / data.CLASSES[label] / f"{i % 3:04d}.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(image).save(target)
    data.import_path(folder, tmp_path / "cache")
    np.testing.assert_array_equal(
        data.load_split("train", tmp_path / "cache").images, tiny_images("train")[0]
    )


def test_classes_groups_and_ids():
    assert data.CLASSES[0] == "airplane" and data.CLASSES[-1] == "truck"
    assert set(data.VEHICLES) == {"airplane", "automobile", "ship", "truck"}
    assert len(data.ANIMALS) == 6 and not data.ANIMALS & data.VEHICLES
    assert data.parse_image_id("train-01234") == ("train", 1234)
    # Non-ASCII digits (full-width, Arabic-Indic) would be int()'s aliases of test-00001.
    for bad in ("val-00001", "test-1", "test-abcde", "../etc", "test-００００１", "test-٠٠٠٠١"):
        with pytest.raises(ValueError, match="five ASCII digits"):
            data.parse_image_id(bad)
        assert not re.fullmatch(data.IMAGE_ID_PATTERN, bad)
    assert re.fullmatch(data.IMAGE_ID_PATTERN, "train-01234")


def test_unknown_class_folder_is_refused_and_cache_untouched(tmp_path, image_tree_tarball):
    root = tmp_path / "cache"
    data.import_path(image_tree_tarball(name="good.tar.gz"), root)
    before = data.load_split("train", root).images.copy()
    bad = image_tree_tarball({"cifar/train/unicorn/0000.png": b"x"}, name="bad.tar.gz")
    with pytest.raises(data.DataError, match="unknown class folder 'unicorn'"):
        data.import_path(bad, root)
    np.testing.assert_array_equal(data.load_split("train", root).images, before)
    assert not [p for p in root.parent.iterdir() if p.name.startswith(".cifar10-")]


def test_wrong_size_image_is_refused(tmp_path, image_tree_tarball):
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (64, 64)).save(buffer, format="PNG")
    bad = image_tree_tarball({"cifar/test/cat/0099.png": buffer.getvalue()})
    with pytest.raises(data.DataError, match=r"0099.png is 64x64, expected 32x32"):
        data.import_path(bad, tmp_path / "cache")
    assert not data.is_imported(tmp_path / "cache")


def test_truncated_archive_is_refused(tmp_path, image_tree_tarball):
    good = image_tree_tarball()
    truncated = tmp_path / "truncated.tar.gz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(data.DataError, match="truncated.tar.gz is not a readable CIFAR-10 archive"):
        data.import_path(truncated, tmp_path / "cache")
    assert not data.is_imported(tmp_path / "cache")


def test_incomplete_official_archive_is_refused(tmp_path, official_archive):
    with pytest.raises(data.DataError, match="lacks data_batch_3"):
        data.import_path(official_archive(drop="data_batch_3"), tmp_path / "cache")


def test_missing_cache_names_the_fix(tmp_path):
    with pytest.raises(data.DataError, match="protocomm data import"):
        data.load_split("train", tmp_path)


def _serve(folder: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    handler = partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


def test_fetch_downloads_checks_md5_and_imports(tmp_path, official_archive):
    archive = official_archive()
    md5 = hashlib.md5(archive.read_bytes()).hexdigest()
    server, base = _serve(archive.parent)
    try:
        seen: list[int] = []
        counts = data.fetch(
            tmp_path / "root", f"{base}/{archive.name}", md5, lambda d, t: seen.append(d)
        )
        assert counts == {"train": 30, "test": 20} and seen[-1] == archive.stat().st_size
        with pytest.raises(data.DataError, match="checksum"):
            data.fetch(tmp_path / "other", f"{base}/{archive.name}", "0" * 32)
        assert not data.is_imported(tmp_path / "other")
        assert not list((tmp_path / "other" / "downloads").iterdir())
    finally:
        server.shutdown()


def test_cli_import_and_errors(tmp_path, monkeypatch, capsys, image_tree_tarball):
    monkeypatch.setenv("PROTOCOMM_DATA_DIR", str(tmp_path / "cache"))
    assert main(["data", "import", str(image_tree_tarball())]) == 0
    assert "imported 30 train and 20 test images" in capsys.readouterr().out
    assert main(["data", "import", str(tmp_path / "nope.tar.gz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("protocomm: error: ") and "nope.tar.gz does not exist" in err
    assert "Traceback" not in err


def test_fetch_refuses_what_urllib_cannot_download(tmp_path):
    with pytest.raises(data.DataError, match="expected an http"):
        data.fetch(tmp_path, "cifar-10-python.tar.gz")
    assert not (tmp_path / "downloads").exists()
