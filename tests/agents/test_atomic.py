"""Folder swaps: a concurrent reader never finds the folder missing or half written."""

from __future__ import annotations

import errno
import sys
import threading
from pathlib import Path

import pytest

from agents import atomic

PAYLOAD_LINES = 2_000
"""Lines of each version's file: long enough that a partial file would show."""


def write_version(target: Path, version: int) -> None:
    with atomic.replaced_folder(target) as staging:
        (staging / "file").write_text(f"{version}\n" * PAYLOAD_LINES)


def read_version(target: Path) -> int:
    """The version in ``target/file``; fails on a missing or mixed file."""
    lines = (target / "file").read_text().splitlines()
    assert len(lines) == PAYLOAD_LINES and len(set(lines)) == 1, "a half-written file"
    return int(lines[0])


@pytest.mark.skipif(sys.platform != "linux", reason="the gap-free exchange is Linux's")
def test_a_concurrent_reader_always_finds_a_whole_folder(tmp_path: Path) -> None:
    target = tmp_path / "artifact"
    write_version(target, 0)
    swaps, reads, stop = 200, [0], threading.Event()
    failures: list[BaseException] = []

    def reader() -> None:
        last = 0
        try:
            while not stop.is_set():
                version = read_version(target)
                assert version >= last, f"went back from {last} to {version}"
                last, reads[0] = version, reads[0] + 1
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            failures.append(exc)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # hand the reader the GIL often, also inside a swap
    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for version in range(1, swaps + 1):
            write_version(target, version)
            if failures:
                break
    finally:
        stop.set()
        thread.join()
        sys.setswitchinterval(interval)
    assert not failures, f"after {reads[0]} reads: {failures[0]!r}"
    assert reads[0] > swaps / 4 and read_version(target) == swaps
    assert [p.name for p in tmp_path.iterdir()] == ["artifact"]  # no staging left behind


def test_a_failing_block_leaves_the_target_untouched(tmp_path: Path) -> None:
    target = tmp_path / "artifact"
    write_version(target, 1)
    with (
        pytest.raises(RuntimeError, match="interrupted"),
        atomic.replaced_folder(target) as staging,
    ):
        (staging / "file").write_text("half")
        raise RuntimeError("interrupted")
    assert read_version(target) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["artifact"]


def test_the_first_install_is_a_plain_rename(tmp_path: Path) -> None:
    target = tmp_path / "new" / "artifact"
    write_version(target, 7)
    assert read_version(target) == 7 and [p.name for p in target.parent.iterdir()] == ["artifact"]


@pytest.mark.skipif(sys.platform != "linux", reason="renameat2 is Linux's")
def test_exchange_swaps_two_folders(tmp_path: Path) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    write_version(first, 1)
    write_version(second, 2)
    atomic.exchange(first, second)
    assert read_version(first) == 2 and read_version(second) == 1
    with pytest.raises(FileNotFoundError):
        atomic.exchange(first, tmp_path / "missing")


def test_without_exchange_the_folder_is_renamed_aside(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def unsupported(first: Path, second: Path) -> None:
        raise OSError(errno.EINVAL, "not on this filesystem")

    monkeypatch.setattr(atomic, "exchange", unsupported)
    target = tmp_path / "artifact"
    for version in range(3):
        write_version(target, version)
        assert read_version(target) == version
    assert [p.name for p in tmp_path.iterdir()] == ["artifact"]


def test_a_failed_rename_in_puts_the_old_folder_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "artifact"
    write_version(target, 1)
    staging = tmp_path / ".artifact-staging"
    staging.mkdir()
    rename = Path.rename

    def refuse_staging(self: Path, to: Path) -> Path:
        if self == staging:
            raise PermissionError(errno.EACCES, "refused", str(self))
        return rename(self, to)

    monkeypatch.setattr(Path, "rename", refuse_staging)
    with pytest.raises(PermissionError):
        atomic.rename_aside(staging, target)
    assert read_version(target) == 1


def test_other_exchange_errors_are_not_hidden(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def denied(first: Path, second: Path) -> None:
        raise PermissionError(errno.EACCES, "denied")

    monkeypatch.setattr(atomic, "exchange", denied)
    target = tmp_path / "artifact"
    write_version(target, 1)
    with pytest.raises(PermissionError):
        write_version(target, 2)
    assert read_version(target) == 1
