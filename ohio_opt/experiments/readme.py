"""Result blocks of a markdown file, regenerated from the store.

A block is the text between ``<!-- results:DOMAIN:PRESET begin -->`` and
``<!-- results:DOMAIN:PRESET end -->``; :func:`update_blocks` replaces each block's body with
the table :func:`render_markdown` makes from the store, and :func:`stale_blocks` names the
blocks whose body differs from it (what ``ohio results readme --check`` and the tests use).
``<!-- results:DOMAIN:PRESET:VIEW begin -->`` … ``<!-- results:DOMAIN:PRESET:VIEW end -->``
holds the domain's view ``VIEW`` of the same table instead (:meth:`Domain.views`).

``<!-- results:summary begin -->`` … ``<!-- results:summary end -->`` holds one table over
the domain pages of the store (``RESULTS/<domain>/README.md``): a row per table they hold,
with our verdicts on the paper's claims beside the verdicts on the paper's own numbers and a
link to the page (:func:`render_summary`).
"""

from __future__ import annotations

import re
from collections.abc import Callable

from ohio_opt.errors import InputError

from .domain import Domain, domain
from .store import Store
from .table import ResultTable, build_table, render_markdown

__all__ = ["BLOCK", "SUMMARY", "blocks", "update_blocks", "stale_blocks", "render_summary"]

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


SUMMARY = re.compile(r"(<!-- results:summary begin -->\n)(?P<body>.*?)"
                     r"(?P<end><!-- results:summary end -->)", re.S)


def _verdicts(table: ResultTable, which: str) -> str:
    counts: dict[str, int] = {}
    for check in table.claims:
        verdict = check.verdict if which == "ours" else check.paper_verdict
        counts[verdict] = counts.get(verdict, 0) + 1
    order = ("holds", "does not hold", "undetermined", "not checked")
    return ", ".join(f"{counts[v]} {v}" for v in order if v in counts) or "no claims"


def render_summary(store: Store, lookup: Callable[[str], Domain] = domain) -> str:
    """One markdown table over the domain pages of ``store``: per table they hold, its
    entries and seeds, our verdicts on the paper's claims, the verdicts on the paper's own
    numbers, and the page (linked relative to the folder above the store)."""
    lines = ["| table | budget | entries (with a paper figure) | seeds | the paper's claims "
             "on ours | on the paper's numbers | page |", "|---|---|---|---|---|---|---|"]
    for page in sorted(store.root.glob("*/README.md")):
        link = f"{store.root.name}/{page.parent.name}/README.md"
        for m in BLOCK.finditer(page.read_text()):
            if m["view"] is not None:
                continue
            table = build_table(lookup(m["domain"]), store, m["preset"])
            entries = list(table.entries.values())
            with_paper = sum(1 for e in entries if e.paper is not None)
            seeds = sorted({s for e in entries for s in e.seeds})
            seed_text = (", ".join(map(str, seeds)) if len(seeds) <= 3
                         else f"{len(seeds)} seeds")
            lines.append(f"| {m['domain']} | `{m['preset']}` | {len(entries)} ({with_paper}) "
                         f"| {seed_text or '–'} | {_verdicts(table, 'ours')} | "
                         f"{_verdicts(table, 'paper')} | [{link}]({link}) |")
    return "\n".join(lines) + "\n"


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
    text = BLOCK.sub(_render(store, lookup), text)
    if SUMMARY.search(text):
        summary = render_summary(store, lookup)
        text = SUMMARY.sub(lambda m: m.group(1) + summary + m["end"], text)
    return text


def stale_blocks(text: str, store: Store,
                 lookup: Callable[[str], Domain] = domain) -> list[tuple[str, str]]:
    """The ``(domain, preset)`` blocks of ``text`` whose body differs from the store."""
    out = []
    for m in BLOCK.finditer(text):
        if _render(store, lookup)(m) != m.group(0):
            out.append((m["domain"], m["preset"] if m["view"] is None
                        else f"{m['preset']}:{m['view']}"))
    summary = SUMMARY.search(text)
    if summary is not None and summary["body"] != render_summary(store, lookup):
        out.append(("summary", ""))
    return out
