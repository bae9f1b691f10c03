"""Result blocks of a markdown file, regenerated from the store.

A block is the text between ``<!-- results:DOMAIN:PRESET begin -->`` and
``<!-- results:DOMAIN:PRESET end -->``; :func:`update_blocks` replaces each block's body with
the table :func:`render_markdown` makes from the store, and :func:`stale_blocks` names the
blocks whose body differs from it (what ``ohio results readme --check`` and the tests use).
``<!-- results:DOMAIN:PRESET:VIEW begin -->`` … ``<!-- results:DOMAIN:PRESET:VIEW end -->``
holds the domain's view ``VIEW`` of the same table instead (:meth:`Domain.views`).
"""

from __future__ import annotations

import re
from collections.abc import Callable

from ohio_opt.errors import InputError

from .domain import Domain, domain
from .store import Store
from .table import build_table, render_markdown

__all__ = ["BLOCK", "blocks", "update_blocks", "stale_blocks"]

BLOCK = re.compile(
    r"(<!-- results:(?P<domain>[\w.-]+):(?P<preset>[\w.-]+)(?::(?P<view>[\w.-]+))? begin -->\n)"
    r"(?P<body>.*?)"
    r"(?P<end><!-- results:(?P=domain):(?P=preset)(?(view):(?P=view)) end -->)", re.S)


def blocks(text: str) -> list[tuple[str, str]]:
    """The ``(domain, preset)`` of every result block in ``text``, in order (a view's
    block as ``(domain, "preset:view")``)."""
    found = [(m["domain"], m["preset"] if m["view"] is None else f"{m['preset']}:{m['view']}")
             for m in BLOCK.finditer(text)]
    opened = len(re.findall(r"<!-- results:[\w.-]+:[\w.-]+(?::[\w.-]+)? begin -->", text))
    if opened != len(found):
        raise InputError(f"{opened} result block(s) begin but only {len(found)} end with the "
                         "matching '<!-- results:DOMAIN:PRESET end -->' marker.")
    return found


def _render(store: Store, lookup: Callable[[str], Domain]) -> Callable[[re.Match[str]], str]:
    def render(m: re.Match[str]) -> str:
        dom = lookup(m["domain"])
        table = build_table(dom, store, m["preset"])
        body = render_markdown(table) if m["view"] is None else dom.view(m["view"])(table)
        return m.group(1) + body.rstrip("\n") + "\n" + m["end"]

    return render


def update_blocks(text: str, store: Store,
                  lookup: Callable[[str], Domain] = domain) -> str:
    """``text`` with every result block's body regenerated from ``store``."""
    blocks(text)
    return BLOCK.sub(_render(store, lookup), text)


def stale_blocks(text: str, store: Store,
                 lookup: Callable[[str], Domain] = domain) -> list[tuple[str, str]]:
    """The ``(domain, preset)`` blocks of ``text`` whose body differs from the store."""
    out = []
    for m in BLOCK.finditer(text):
        if _render(store, lookup)(m) != m.group(0):
            out.append((m["domain"], m["preset"] if m["view"] is None
                        else f"{m['preset']}:{m['view']}"))
    return out
