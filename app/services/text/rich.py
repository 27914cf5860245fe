"""Experimenter-written page text (consent, instructions, contact): Markdown to safe HTML.

The text comes from a study's settings and is shown to every participant, so it is
treated as untrusted: Markdown is rendered with raw HTML switched off, and the result
goes through an allow-list sanitiser (nh3) that keeps only formatting tags, links to
http(s) and mailto addresses, and no attributes but a link's address. Links open in a
new tab (the study stays open in its own) with ``rel="noopener noreferrer"``.
"""

from __future__ import annotations

from collections.abc import Mapping

import nh3
from markdown_it import MarkdownIt
from markdown_it.rules_core import StateCore
from markupsafe import Markup

ALLOWED_TAGS = frozenset(
    {"p", "br", "hr", "strong", "em", "code", "pre", "blockquote", "ul", "ol", "li", "a"}
    | {"h2", "h3", "h4", "h5", "h6", "table", "thead", "tbody", "tr", "th", "td"}
)
"""Formatting only; no h1 (each page has its own), images, forms, frames or scripts."""
LINK_SCHEMES = frozenset({"http", "https", "mailto"})


def _shift_headings(state: StateCore) -> None:
    """``# Title`` becomes an h2: the page's own title is its only h1."""
    for token in state.tokens:
        if token.type in ("heading_open", "heading_close"):
            token.tag = f"h{min(int(token.tag[1]) + 1, 6)}"


_markdown = MarkdownIt("commonmark", {"html": False}).enable("table")
_markdown.core.ruler.push("shift_headings", _shift_headings)
_cleaner = nh3.Cleaner(
    tags=set(ALLOWED_TAGS),
    clean_content_tags={"script", "style"},
    attributes={"a": {"href"}, "*": set()},  # "*": no generic ones (lang, title)
    url_schemes=set(LINK_SCHEMES),
    url_relative="deny",
    link_rel="noopener noreferrer",
    set_tag_attribute_values={"a": {"target": "_blank"}},
)


def render_markdown(text: str | None) -> Markup | None:
    """Markdown (or plain text) as sanitised HTML; None for empty text (use the default).

    Example:
        >>> render_markdown("Read *this* <script>alert(1)</script>")
        Markup('<p>Read <em>this</em> &lt;script&gt;alert(1)&lt;/script&gt;</p>\\n')
    """
    if text is None or not text.strip():
        return None
    return Markup(_cleaner.clean(_markdown.render(text)))


def render_inline(text: str | None) -> Markup | None:
    """One line of Markdown (a contact, an approval number) without a paragraph around it."""
    if text is None or not text.strip():
        return None
    return Markup(_cleaner.clean(_markdown.renderInline(" ".join(text.split()))))


def study_texts(config: Mapping[str, object]) -> dict[str, Markup | None]:
    """A study's own page texts from ``Study.config``, rendered; None where the study has
    none (older studies lack the keys), and the page shows its default text."""

    def text(key: str) -> str | None:
        value = config.get(key)
        return value if isinstance(value, str) else None

    return {
        "consent": render_markdown(text("consent_text")),
        "instructions": render_markdown(text("instructions_text")),
        "contact": render_inline(text("researcher_contact")),
        "ethics": render_inline(text("ethics_approval")),
    }
