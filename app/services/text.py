"""Free text from participants and API clients, made safe to embed, store and export."""

from __future__ import annotations

import unicodedata

from app.services.errors import Invalid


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
