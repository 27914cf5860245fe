"""Write a folder all at once: readers see the old folder or the new one, never half of one.

:func:`replaced_folder` fills a staging folder beside the target, then swaps it in. On
Linux the swap is one ``renameat2(RENAME_EXCHANGE)`` call, which exchanges the two names
in a single step, so a reader always finds the target (old or new). Where that call is
unavailable (another OS, a kernel older than 3.15, a filesystem without support), the
old folder is renamed aside first and the new one renamed in after it: readers still
never see a half-written folder, but for the moment between the two renames the target
is missing. Only the exchange path is gap-free.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

AT_FDCWD = -100
"""renameat2's "relative to the working directory" (paths here are used as given)."""
RENAME_EXCHANGE = 2
"""renameat2's flag: atomically exchange the two paths (linux/fs.h)."""
UNSUPPORTED = frozenset({errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP})
"""Errors meaning "this system cannot exchange", not "this exchange went wrong"."""


@contextmanager
def replaced_folder(target: Path) -> Iterator[Path]:
    """Yield an empty staging folder beside ``target``; on success it replaces ``target``.

    If the block raises, the staging folder is removed and ``target`` is left as it was.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    staging.chmod(0o755)
    try:
        yield staging
        install(staging, target)
    finally:
        if staging.exists():  # the new folder after a failure, the old one after a swap
            shutil.rmtree(staging)


def install(staging: Path, target: Path) -> None:
    """Put ``staging`` at ``target``; an old ``target`` ends up at ``staging`` or is deleted."""
    if not target.exists():
        staging.rename(target)
        return
    try:
        exchange(staging, target)
    except OSError as exc:
        if exc.errno not in UNSUPPORTED:
            raise
        rename_aside(staging, target)


def exchange(first: Path, second: Path) -> None:
    """Swap the names of two existing paths in one step (Linux ``renameat2``).

    Raises OSError with errno ENOSYS where libc has no ``renameat2``, EINVAL where the
    kernel or filesystem does not support the exchange.
    """
    renameat2 = _renameat2()
    if renameat2 is None:
        raise OSError(errno.ENOSYS, "renameat2 is not available here", str(first))
    status = renameat2(AT_FDCWD, os.fsencode(first), AT_FDCWD, os.fsencode(second), RENAME_EXCHANGE)
    if status != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code), str(first), None, str(second))


def rename_aside(staging: Path, target: Path) -> None:
    """The fallback swap: ``target`` to a hidden sibling, ``staging`` in, the sibling deleted.

    Between the two renames ``target`` is missing; if the second rename fails, the old
    folder is put back.
    """
    aside = staging.with_name(f"{staging.name}-old")  # staging's name is unique
    target.rename(aside)
    try:
        staging.rename(target)
    except BaseException:
        aside.rename(target)
        raise
    shutil.rmtree(aside)


@functools.cache
def _renameat2() -> Callable[..., int] | None:
    """libc's renameat2 (glibc 2.28+), or None where there is none."""
    if sys.platform != "linux":
        return None
    function = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if function is None:
        return None
    function.argtypes = (
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    )
    function.restype = ctypes.c_int
    return function
