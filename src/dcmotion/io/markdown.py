"""Markdown tables: the one writer behind every table dcmotion prints or writes (the protocol's
results, the paper's tables, the tokenizer ablation, a reconstruction row)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

__all__ = ["markdown_table"]


def _cell(value) -> str:
    """A cell's text: a '|' (as in "z | text", diffusion of z given the text) would end the
    cell, so it is escaped."""
    return str(value).replace("|", "\\|")


def markdown_table(header: Sequence[str], rows: Iterable[Sequence]) -> list[str]:
    """The lines of a table: the header, the `| --- |` rule, one line per row (each row as many
    cells as the header; cells are written with `str`)."""
    lines = [
        "| " + " | ".join(_cell(h) for h in header) + " |",
        "| " + " | ".join("---" for _ in header) + " |",
    ]
    for row in rows:
        row = list(row)
        if len(row) != len(header):
            raise ValueError(f"a table row has {len(row)} cells for {len(header)} columns: {row}")
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return lines
