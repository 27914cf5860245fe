"""The errors a user can fix, all under one base.

The ``protocomm`` command prints any :class:`ProtocommError` as one sentence and exits
with status 2; every other exception is a bug and shows its traceback. Raise these only
for the user's mistakes (a bad flag, a missing file, an artifact that is not installed),
never to hide a failure of the code.
"""

from __future__ import annotations


class ProtocommError(Exception):
    """Something the user can fix; its message is one sentence saying what and how."""


class UsageError(ProtocommError):
    """A bad command line or input file."""


class ConfigError(ProtocommError, ValueError):
    """Settings that are out of range, unknown or contradict each other."""


class DataError(ProtocommError):
    """CIFAR-10 is missing, incomplete or not what it should be."""


class ArtifactError(ProtocommError):
    """A model artifact is missing, corrupt or of the wrong kind."""


class LanguageError(ProtocommError, ValueError):
    """Text the language embedder cannot embed (empty, too long, not text)."""


class AnalysisError(ProtocommError, ValueError):
    """An export that cannot be analyzed (missing columns, unknown groups, no rows)."""
