"""Markdown tables for the benchmark scripts (they print, docs/benchmarks.md quotes)."""


def fmt_row(cells):
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table(header, rows):
    print(fmt_row(header))
    print(fmt_row(["---"] * len(header)))
    for r in rows:
        print(fmt_row(r))
    print()
