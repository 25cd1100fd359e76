"""Markdown for researcher-written text (task instructions), with raw HTML escaped."""

from __future__ import annotations

from functools import cache

from markdown_it import MarkdownIt
from markupsafe import Markup


@cache
def _parser() -> MarkdownIt:
    # "html": False escapes any HTML in the source, so instructions cannot inject script.
    return MarkdownIt("commonmark", {"html": False, "linkify": False, "typographer": True})


def render_markdown(text: str) -> Markup:
    return Markup(_parser().render(text or ""))
