"""Execute every chapter notebook, timed, check it, and write the executed copies for the book.

    python .ci/execute_notebooks.py [--fast] [--out book/chapters] [NOTEBOOK ...]

Fails (exit 1, one line per problem naming the notebook and the cell) when

- a source notebook in chapters/ carries outputs or execution counts (they are committed clean);
- a chapter does not open with its outcomes ("After this chapter you will be able to" and a list)
  or does not end with "## Exercises";
- a section heading is not numbered as the chapter's: "## C.K Title" with C the chapter and
  K = 1, 2, ... in order (only "## Exercises" goes without a number);
- the prose types a measured-looking number instead of gluing the value a cell computed (a
  number with a unit such as dB, s, ×, %, MB or px: see .ci/prose_numbers.py);
- a cell raises, or a code cell of the executed copy has no execution_count or an error output;
- a figure has an axis without a label, or a numeric axis whose label has no unit in brackets
  ("[s]", "[dB]", "[px]", "[dimensionless]", ...);
- figures and captions do not pair up: every code cell with an image output is followed by a
  markdown cell opening with "**Figure C.K.**" (C the chapter, K = 1, 2, ... in order), and every
  such caption follows a cell with an image (a cell tagged `figure-if-data` may draw nothing);
- an exercise's check does not run, or does not fail on a wrong answer: every cell tagged
  `exercise-answer` is followed by a cell tagged `exercise-check`; after the notebook has run,
  the check is run again with every number the answer cell assigns made wrong (an integer n
  by n + 1, a float x by 3x + 1) and must raise AssertionError;
- with --fast (what CI runs), a chapter takes longer than its budget: the lesser of its wall
  time and its kernel's CPU seconds. On a quiet machine that is the wall time (a chapter on
  one torch thread spends as much CPU as wall time, one on more threads more); on a shared,
  busy machine the wall time grows with the other jobs' load and the CPU time does not. The
  lesser is never below the wall time the chapter would take on a quiet machine, since
  neither of them is. Both are printed.

The executed notebooks are written to --out, where book/_toc.yml finds them (without the extra
wrong-answer cells); the sources in chapters/ stay without outputs.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError, CellTimeoutError

sys.path.insert(0, str(Path(__file__).resolve().parent))
import prose_numbers  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# Seconds each chapter may take in fast mode on 2 cores (from the issues' acceptance criteria),
# checked against min(wall time, the kernel's CPU seconds): see the docstring.
BUDGET_S = {"01": 180, "02": 180, "03": 240, "04": 240, "05": 240, "06": 240, "07": 300,
            "08": 330}
CAPTION = re.compile(r"\*\*Figure (\d+)\.(\d+)\.\*\*")
UNIT = re.compile(r"\[[^\]]+\]")
OUTCOMES = "After this chapter you will be able to"
WRONG_ANSWER_TAG = "ci-wrong-answer"
AUDIT_ENV = "NERF_EDU_FIGURE_AUDIT"


# ---------------------------------------------------------------------------------------------
# Runs inside the kernel: every figure that is rendered (inline display or savefig) is audited
# for axis labels and units, and the findings are appended to the file named by $AUDIT_ENV.


def install_figure_audit() -> None:
    """Wrap matplotlib's print_figure so that each rendered figure's axes are checked."""
    from matplotlib.backend_bases import FigureCanvasBase

    original = FigureCanvasBase.print_figure
    if getattr(original, "_nerf_edu_audit", False):
        return

    def print_figure(self, *args, **kwargs):
        try:
            _audit(self.figure)
        except Exception as err:  # never break a plot because the audit failed
            _write_audit({"problems": [f"figure audit failed: {err!r}"]})
        return original(self, *args, **kwargs)

    print_figure._nerf_edu_audit = True
    FigureCanvasBase.print_figure = print_figure


def _write_audit(entry: dict) -> None:
    path = os.environ.get(AUDIT_ENV)
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry) + "\n")


def _is_categorical(axis) -> bool:
    """True for an axis whose ticks are names (bars of methods, meshes, ...), not numbers."""
    from matplotlib.category import StrCategoryConverter

    if isinstance(axis.get_converter(), StrCategoryConverter):
        return True
    labels = axis.get_major_formatter().format_ticks(axis.get_majorticklocs())
    for label in labels:
        text = str(label).replace("\\mathdefault", "").replace("\\times", "")
        if not re.fullmatch(r"[-+\u22120-9.,eE^${}\u00d7 %]*", text):
            return True
    return False


def _axis_label(ax, which: str) -> str:
    label = (ax.get_xlabel() if which == "x" else ax.get_ylabel()).strip()
    if label:
        return label
    shared = ax.get_shared_x_axes() if which == "x" else ax.get_shared_y_axes()
    for other in shared.get_siblings(ax):
        other_label = (other.get_xlabel() if which == "x" else other.get_ylabel()).strip()
        if other_label:
            return other_label
    return ""


def _audit(fig) -> None:
    title = fig._suptitle.get_text() if fig._suptitle is not None else ""
    problems = []
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        name = ax.get_title() or title or "untitled axes"
        has_content = bool(ax.lines or ax.images or ax.collections or ax.patches)
        if ax.get_label() == "<colorbar>":
            label = ax.get_ylabel() or ax.get_xlabel()
            if not UNIT.search(label):
                problems.append(f"colour bar of '{name}': label '{label}' has no [unit]")
            continue
        # A 3D axes turns the 2D frame off and draws its own three axes (``_axis3don``).
        three_d = ax.name == "3d"
        if not (ax._axis3don if three_d else ax.axison):
            if has_content:
                problems.append(f"'{name}': axes are turned off; label them (e.g. 'x [px]')")
            continue
        for which in ("x", "y", "z") if three_d else ("x", "y"):
            axis = getattr(ax, f"{which}axis")
            if not axis.get_visible():
                continue
            label = ax.get_zlabel().strip() if which == "z" else _axis_label(ax, which)
            if not label:
                problems.append(f"'{name}': no {which} label")
            elif not _is_categorical(axis) and not UNIT.search(label):
                problems.append(f"'{name}': {which} label '{label}' has no [unit]")
    _write_audit({"figure": title, "problems": problems})


# ---------------------------------------------------------------------------------------------
# Runs here: structure of the sources, execution, and the checks of the executed copies.


def _tags(cell) -> list[str]:
    return list(cell.get("metadata", {}).get("tags", []))


def check_source(nb, name: str) -> list[str]:
    """The committed notebook: no outputs, outcomes first, exercises with checks last."""
    problems = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None):
            problems.append(f"{name}: cell {i} (id {cell.get('id')}) has outputs or an "
                            "execution count; commit it cleared (Jupyter: Clear All Outputs)")
    first = nb.cells[0] if nb.cells else None
    if first is None or first.cell_type != "markdown" or OUTCOMES not in first.source or \
            not re.search(r"^\s*[-*] ", first.source.split(OUTCOMES, 1)[-1], re.M):
        problems.append(f"{name}: the first cell must list the outcomes: '{OUTCOMES}' and a list")
    headings = [c.source for c in nb.cells if c.cell_type == "markdown"
                and re.match(r"\s*## ", c.source)]
    if not headings or not re.match(r"\s*## Exercises\b", headings[-1]):
        problems.append(f"{name}: the last section must be '## Exercises'")
    chapter = int(name[:2]) if name[:2].isdigit() else None
    number = 0
    for heading in headings:
        title = heading.strip().splitlines()[0]
        if re.match(r"## Exercises\b", title) or chapter is None:
            continue
        number += 1
        if not title.startswith(f"## {chapter}.{number} "):
            problems.append(f"{name}: section '{title}' should be numbered "
                            f"'## {chapter}.{number} ...' (chapter.section, in order)")
    problems += prose_numbers.check_notebook(nb, name)
    answers = [i for i, c in enumerate(nb.cells) if "exercise-answer" in _tags(c)]
    if not answers:
        problems.append(f"{name}: no cell tagged 'exercise-answer'")
    for i in answers:
        nxt = next((j for j in range(i + 1, len(nb.cells)) if nb.cells[j].cell_type == "code"),
                   None)
        if nxt is None or "exercise-check" not in _tags(nb.cells[nxt]):
            problems.append(f"{name}: the code cell after exercise-answer cell {i} must be "
                            "tagged 'exercise-check'")
    return problems


def _assigned_names(source: str) -> list[str]:
    names = []
    for node in ast.parse(source).body:
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, ast.AnnAssign) else []
        names += [t.id for t in targets if isinstance(t, ast.Name)]
    return list(dict.fromkeys(names))


WRONG = ("def _ci_wrong(v):\n"
         "    if isinstance(v, bool) or not isinstance(v, (int, float)):\n"
         "        raise TypeError(f'cannot make a wrong answer from {v!r}')\n"
         "    return v + 1 if isinstance(v, int) else 3 * v + 1\n")


def add_wrong_answer_cells(nb) -> int:
    """Append, for each exercise, a cell that re-runs its check on a wrong answer."""
    count = 0
    cells = list(nb.cells)
    for i, cell in enumerate(cells):
        if "exercise-answer" not in _tags(cell):
            continue
        check = next(c for c in cells[i + 1:] if c.cell_type == "code")
        names = _assigned_names(cell.source)
        lines = [WRONG] + [f"{n} = _ci_wrong({n})" for n in names] + [check.source]
        extra = nbformat.v4.new_code_cell("\n".join(lines))
        extra.metadata["tags"] = [WRONG_ANSWER_TAG, "raises-exception"]
        extra.metadata["answer_cell"] = i
        nb.cells.append(extra)
        count += 1
    return count


def check_executed(nb, name: str, audit: list[dict]) -> list[str]:
    """The executed copy: every cell ran cleanly, figures are labelled and captioned."""
    problems = []
    chapter = int(name[:2]) if name[:2].isdigit() else None
    by_cell = {}
    for entry in audit:
        by_cell.setdefault(entry["cell_index"], []).append(entry)
    figure_number = 0
    cells = nb.cells
    for i, cell in enumerate(cells):
        where = f"{name}: cell {i} (id {cell.get('id')})"
        if cell.cell_type == "markdown":
            m = CAPTION.match(cell.source.lstrip())
            if m:
                figure_number += 1
                if (int(m[1]), int(m[2])) != (chapter, figure_number):
                    problems.append(f"{where}: caption '{m[0]}' should be "
                                    f"'**Figure {chapter}.{figure_number}.**'")
                prev = cells[i - 1] if i else None
                if prev is None or prev.cell_type != "code" or not (
                        _has_image(prev) or "figure-if-data" in _tags(prev)):
                    problems.append(f"{where}: caption '{m[0]}' does not follow a figure")
            continue
        if cell.cell_type != "code":
            continue
        if cell.execution_count is None:
            problems.append(f"{where}: not executed (no execution_count)")
        for out in cell.outputs:
            if out.output_type == "error":
                problems.append(f"{where}: error output {out.ename}: {out.evalue}")
        if _has_image(cell):
            nxt = cells[i + 1] if i + 1 < len(cells) else None
            if nxt is None or nxt.cell_type != "markdown" or \
                    not CAPTION.match(nxt.source.lstrip()):
                problems.append(f"{where}: draws a figure but the next cell is not a caption "
                                "'**Figure C.K.** ...'")
        for entry in by_cell.get(i, []):
            problems += [f"{where}: figure '{entry.get('figure', '')}': {p}"
                         for p in entry["problems"]]
    return problems


def _has_image(cell) -> bool:
    return any(out.output_type in ("display_data", "execute_result")
               and any(k.startswith("image/") for k in out.get("data", {}))
               for out in cell.get("outputs", []))


def check_wrong_answers(extra_cells, source_cells, name: str) -> list[str]:
    problems = []
    for cell in extra_cells:
        i = cell.metadata["answer_cell"]
        errors = [out for out in cell.outputs if out.output_type == "error"]
        if not errors:
            problems.append(f"{name}: the check after exercise cell {i} (id "
                            f"{source_cells[i].get('id')}) passes with a wrong answer")
        elif errors[0].ename != "AssertionError":
            problems.append(f"{name}: the check after exercise cell {i} raised "
                            f"{errors[0].ename} on a wrong answer instead of AssertionError: "
                            f"{errors[0].evalue}")
    return problems


ANSI = re.compile(r"\x1b\[[0-9;]*m")


def describe_failure(nb, err: CellExecutionError) -> str:
    """Which cell failed, on which line, with what: ``cell 27 (id f4061aa3), line `assert
    gain > 0.0`: AssertionError: ...`` (an assert without a message says nothing by itself)."""
    for index, cell in enumerate(nb.cells):
        for out in cell.get("outputs", []) if cell.cell_type == "code" else []:
            if out.get("output_type") == "error":
                lines = [ANSI.sub("", t) for t in out.get("traceback", [])]
                arrows = [ln.split("---->", 1)[1].strip() for tb in lines
                          for ln in tb.splitlines() if "---->" in ln]
                where = f", line `{arrows[-1].split(' ', 1)[-1].strip()}`" if arrows else ""
                return (f"cell {index} (id {cell.get('id')}){where}: {out.get('ename')}: "
                        f"{out.get('evalue')}")
    text = str(err).strip()
    return text.splitlines()[-1] if text else repr(err)


def run(path: Path, out_dir: Path, fast: bool) -> tuple[float, float, list[str]]:
    nb = nbformat.read(path, as_version=4)
    problems = check_source(nb, path.name)
    source_cells = list(nb.cells)
    n_sources = len(nb.cells)
    add_wrong_answer_cells(nb)
    saved = {k: os.environ.get(k) for k in ("NERF_EDU_FAST", AUDIT_ENV)}
    audit_file = tempfile.NamedTemporaryFile("w", suffix=".jsonl", delete=False)
    audit_file.close()
    os.environ["NERF_EDU_FAST"] = "1" if fast else "0"
    os.environ[AUDIT_ENV] = audit_file.name
    setup = (f"import sys as _s; _s.path.insert(0, {str(Path(__file__).parent)!r}); "
             "import execute_notebooks as _ci; _ci.install_figure_audit(); del _s, _ci")
    audit: list[dict] = []
    audit_path = Path(audit_file.name)

    cpu = {"seconds": 0.0}

    def collect_audit(cell, cell_index, execute_reply):  # the kernel wrote them while it ran
        cpu["seconds"] = kernel_cpu_seconds(client) or cpu["seconds"]
        with audit_path.open(encoding="utf-8") as f:
            lines = f.read().splitlines()[len(audit):]
        audit.extend(dict(json.loads(line), cell_index=cell_index) for line in lines)

    client = NotebookClient(
        # fast mode: no cell may take longer than the whole chapter's budget; full size: no limit
        nb, timeout=max(BUDGET_S.values()) if fast else None, kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
        extra_arguments=[f"--IPKernelApp.exec_lines={setup}"], on_cell_executed=collect_audit,
    )
    start = time.perf_counter()
    stopped = False
    try:
        client.execute()
    except CellExecutionError as err:
        stopped = True
        problems.append(f"{path.name}: {describe_failure(nb, err)}")
    except CellTimeoutError:
        stopped = True
        problems.append(f"{path.name}: a cell ran longer than {client.timeout} s (the largest "
                        "chapter budget); make the fast mode smaller")
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    seconds = time.perf_counter() - start
    audit_path.unlink()
    extra = nb.cells[n_sources:]
    nb.cells = nb.cells[:n_sources]
    out_dir.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, out_dir / path.name)
    if not stopped:  # a notebook that stopped early has unexecuted cells: one line is enough
        # What the book renders is what is checked: the copy as written.
        written = nbformat.read(out_dir / path.name, as_version=4)
        problems += check_executed(written, path.name, audit)
        problems += check_wrong_answers(extra, source_cells, path.name)
    return seconds, cpu["seconds"], problems


def kernel_cpu_seconds(client: NotebookClient) -> float | None:
    """User + system CPU seconds of the kernel process so far, its threads and the children it
    waited for included (None: the process cannot be read)."""
    import psutil

    try:
        t = psutil.Process(client.km.provisioner.pid).cpu_times()
    except (AttributeError, TypeError, psutil.Error):
        return None
    return t.user + t.system + t.children_user + t.children_system


def charged_seconds(wall: float, cpu: float | None) -> float:
    """What a chapter's budget is checked against: the lesser of its wall time and its
    kernel's CPU seconds (the wall time where the CPU time could not be read)."""
    return wall if not cpu else min(wall, cpu)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("notebooks", nargs="*", type=Path)
    parser.add_argument("--fast", action="store_true", help="NERF_EDU_FAST=1 and enforce budgets")
    parser.add_argument("--out", type=Path, default=ROOT / "book" / "chapters")
    args = parser.parse_args()
    notebooks = args.notebooks or sorted((ROOT / "chapters").glob("[0-9][0-9]_*.ipynb"))
    if not notebooks:
        print("execute_notebooks: no chapter notebooks found in chapters/", file=sys.stderr)
        return 1
    failures = []
    print(f"{'notebook':42s} {'wall s':>8s} {'CPU s':>8s} {'budget':>7s}  result")
    for path in notebooks:
        seconds, cpu, problems = run(path.resolve(), args.out, args.fast)
        budget = BUDGET_S.get(path.name[:2], 240)
        charged = charged_seconds(seconds, cpu)
        if args.fast and charged > budget:
            problems.append(f"{path.name}: {charged:.0f} s ({seconds:.0f} s wall, {cpu:.0f} s of "
                            f"CPU) is over the {budget} s budget: make its fast mode smaller")
        result = "ok" if not problems else f"FAILED ({len(problems)} problems)"
        print(f"{path.name:42s} {seconds:8.1f} {cpu:8.1f} {budget:7d}  {result}", flush=True)
        for problem in problems:
            print(f"  {problem}", flush=True)
        if problems:
            failures.append(path.name)
    if failures:
        print(f"execute_notebooks: failed: {', '.join(failures)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
