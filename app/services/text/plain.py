"""Free text from participants and API clients, made safe to embed, store and export."""

from __future__ import annotations

import unicodedata

from app.services.errors import Invalid

IGNORABLE_RANGES = (
    (0x034F, 0x034F),  # combining grapheme joiner
    (0x115F, 0x1160),  # Hangul choseong / jungseong fillers
    (0x17B4, 0x17B5),  # Khmer inherent vowels
    (0x180B, 0x180F),  # Mongolian free variation selectors (and the Cf vowel separator)
    (0x2065, 0x2065),  # unassigned, reserved as ignorable
    (0x3164, 0x3164),  # Hangul filler
    (0xFE00, 0xFE0F),  # variation selectors
    (0xFFA0, 0xFFA0),  # halfwidth Hangul filler
    (0xFFF0, 0xFFF8),  # unassigned, reserved as ignorable
    (0xE0000, 0xE0FFF),  # tags and variation selectors supplement
)
"""Unicode's Default_Ignorable_Code_Point characters that are not format characters (Cf):
rendered as nothing, like the Cf ones (from Unicode's DerivedCoreProperties.txt)."""


def plain_text(value: str, what: str) -> str:
    """Whitespace runs -> one space, trimmed; control characters (NUL, C1) dropped.

    Raises Invalid for text that is not valid Unicode (a lone surrogate from JSON ``\\ud800``),
    which neither the tokenizer nor PostgreSQL accept.

    Example:
        >>> plain_text("  a\\x00 cat\\n\\tsat ", "caption")
        'a cat sat'
    """
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise Invalid(f"{what} is not valid Unicode text (it holds a lone surrogate)") from exc
    kept = "".join(ch for ch in value if unicodedata.category(ch) != "Cc" or ch.isspace())
    return " ".join(kept.split())


def invisible(ch: str) -> bool:
    """A character that renders as nothing: a format character (zero-width space and
    joiners, BOM, soft hyphen, bidi controls: category Cf) or another default-ignorable one."""
    if unicodedata.category(ch) == "Cf":
        return True
    point = ord(ch)
    return any(low <= point <= high for low, high in IGNORABLE_RANGES)


def visible_text(value: str, what: str) -> str:
    """``plain_text`` with invisible characters removed, then NFKC-normalized.

    What is left is what a reader sees: a label made only of zero-width characters becomes
    empty, and look-alike forms (full-width letters, ligatures, no-break spaces) become the
    plain ones, so that equal-looking labels compare equal.

    Example:
        >>> visible_text("\\ufeffＣａｔ\\u200b ﬁsh\\u00a0", "label 1")
        'Cat fish'
    """
    kept = "".join(ch for ch in plain_text(value, what) if not invisible(ch))
    # Removing invisible characters first lets NFKC compose what they separated; NFKC can
    # turn characters into whitespace (U+3000), so whitespace is collapsed after it.
    return " ".join(unicodedata.normalize("NFKC", kept).split())
