"""Find measured-looking numbers that a chapter's prose types instead of computing.

A chapter's prose may state a measured value only through myst-nb's ``glue``: a cell computes
it and calls ``glue("name", value, display=False)``, and the markdown writes
``{glue:text}`name:.2f` dB``. This module finds what is left: a number followed by a unit of
measurement (dB, s, min, ×, %, MB, px, mm, ...) written into a markdown cell.

Not counted, because they are not measurements:

- anything inside math (``$...$``, ``$$...$$``), inline code or a code fence (equation
  constants, commands, option values);
- a sentence that cites (``{cite}`key```): its numbers are the cited work's;
- a product of dimensions, ``64 × 4`` or ``1920 × 1080`` (the ``×`` is followed by a number);
- years, section and equation numbers, counts without a unit.

``python .ci/prose_numbers.py chapters/*.ipynb`` prints one line per number found (exit 1 if
any); :func:`execute_notebooks.check_source` runs the same check.
"""

from __future__ import annotations

import re
import sys

#: Units of measured values: decibels, times, ratios, percentages, sizes, lengths, angles, rates.
UNITS = (r"dB|ms|µs|us|ns|s|min|h|×|x|%|[kKMGT]i?B|B|px|mm|cm|m|µm|nm|°|Hz|fps|"
         r"it/s|steps/s")
NUMBER = re.compile(
    r"(?<![\w.^])[-+−~≈]?\d[\d,]*(?:\.\d+)?(?:\s?[–-]\s?\d[\d,]*(?:\.\d+)?)?\s?"
    rf"(?:{UNITS})(?![\w/])"
)
DIMENSION = re.compile(r"\s*[×x]\s*[\d(⟨]")  # "64 × 4", "4 × $4$": a size, not a ratio
CITATION = re.compile(r"\{cite(?::\w+)?\}`")
SENTENCE = re.compile(r"(?<=[.!?;])\s+(?=[A-Z*(\[])|\n\s*\n|\n\s*[-*|] ")


def _strip(text: str) -> str:
    """Markdown without code, math, roles, link targets and HTML comments."""
    text = re.sub(r"```.*?```|~~~.*?~~~", " ", text, flags=re.S)
    text = re.sub(r"<!--.*?-->", " ", text, flags=re.S)
    text = re.sub(r"\$\$.*?\$\$", " ", text, flags=re.S)
    text = re.sub(r"(?<!\\)\$[^$\n]*(?<!\\)\$", " ⟨math⟩ ", text)
    text = re.sub(r"\{[\w:-]+\}`[^`]*`", " ", text)  # {glue:text}`k`, {ref}`x`, {numref}`y`
    text = re.sub(r"`[^`\n]*`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    return text


def unglued_numbers(markdown: str) -> list[tuple[str, str]]:
    """``(number, sentence)`` for each measured-looking number typed into ``markdown``."""
    found = []
    for sentence in SENTENCE.split(markdown):
        if not sentence or CITATION.search(sentence):
            continue
        plain = _strip(sentence)
        for m in NUMBER.finditer(plain):
            value = m.group().strip()
            if value.endswith(("×", "x")) and DIMENSION.match(plain, m.end() - 1):
                continue
            context = " ".join(plain.split())
            found.append((value, context if len(context) <= 160 else context[:157] + "..."))
    return found


def check_notebook(nb, name: str) -> list[str]:
    """One problem line per unglued measured number in the markdown cells of ``nb``."""
    problems = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "markdown":
            continue
        for value, context in unglued_numbers(cell.source):
            problems.append(
                f"{name}: cell {i} (id {cell.get('id')}): the number '{value}' is typed into "
                f"the prose (\"{context}\"); compute it in a cell, glue it (myst_nb.glue) and "
                "write {glue:text}`name` — or, for a full-size run, glue it from the committed "
                "record")
    return problems


def main(paths: list[str]) -> int:
    import nbformat

    problems = []
    for path in paths:
        problems += check_notebook(nbformat.read(path, as_version=4), path)
    print("\n".join(problems) if problems else "no unglued numbers")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
