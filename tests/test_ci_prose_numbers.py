"""CI's check that the chapters' prose glues its measured numbers instead of typing them."""

import importlib.util
import json
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / ".ci" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


prose = _load("prose_numbers")
CHAPTERS = sorted((ROOT / "chapters").glob("[0-9][0-9]_*.ipynb"))


@pytest.mark.parametrize("text, number", [
    ("The hash grid ends at 23.13 dB after the run.", "23.13 dB"),
    ("It trains 4.7× sooner.", "4.7×"),
    ("A step takes 32 s on two cores.", "32 s"),
    ("The grid prunes to 7 % of its cells.", "7 %"),
    ("The index alone is 67 MB.", "67 MB"),
    ("The median error is 1.58 px at 256².", "1.58 px"),
    ("It scored 17.8–18.3 dB.", "17.8–18.3 dB"),
    ("About 2.5 min of training.", "2.5 min"),
    ("| hash | 8× larger table |", "8×"),
])
def test_typed_measurements_are_found(text, number):
    assert [n for n, _ in prose.unglued_numbers(text)] == [number]


@pytest.mark.parametrize("text", [
    "The hash grid ends at {glue:text}`psnr:.2f` dB after {glue:text}`seconds:.0f` s.",
    "Inside math: $\\varepsilon = 10^{-4}$, $t_f = 6$ m, $$\\sigma = 3\\ \\text{dB}$$.",
    "The command `nerf-edu train --max-seconds 600` and ```\n32 px\n```.",
    "The paper reports training over 8× faster {cite}`mueller2022instant`.",
    "A 64 × 4 MLP, a 1920 × 1080 video and a 4 × $4$ matrix.",
    "In 2022, section 4.2 and eq. 3 with 16 levels and 3 seeds.",
])
def test_what_is_not_a_measurement_passes(text):
    assert prose.unglued_numbers(text) == []


def test_a_planted_number_fails_the_notebook_check():
    ex = _load("execute_notebooks")
    nb = nbformat.read(CHAPTERS[0], as_version=4)
    name = CHAPTERS[0].name
    before = ex.check_source(nb, name)
    nb.cells.append(nbformat.v4.new_markdown_cell("This converges in 12.5 s on two cores."))
    problems = [p for p in ex.check_source(nb, name) if p not in before]
    assert len(problems) == 1 and "'12.5 s'" in problems[0] and "glue" in problems[0]


def test_unnumbered_section_fails_the_notebook_check():
    ex = _load("execute_notebooks")
    nb = nbformat.read(CHAPTERS[0], as_version=4)
    nb.cells.insert(3, nbformat.v4.new_markdown_cell("## Some section"))
    assert any("should be numbered" in p for p in ex.check_source(nb, CHAPTERS[0].name))


@pytest.mark.parametrize("path", CHAPTERS, ids=lambda p: p.name[:2])
def test_every_chapter_glues_its_numbers(path):
    assert prose.check_notebook(nbformat.read(path, as_version=4), path.name) == []


def _audit_problems(fig, tmp_path, monkeypatch):
    ex = _load("execute_notebooks")
    path = tmp_path / "audit.jsonl"
    monkeypatch.setenv(ex.AUDIT_ENV, str(path))
    ex._audit(fig)
    lines = path.read_text().splitlines()
    path.unlink()
    return [p for line in lines for p in json.loads(line)["problems"]]


def test_figure_audit_reads_3d_axes(tmp_path, monkeypatch):
    """A 3D axes hides the 2D frame and draws its own: labelled x/y/z with units pass, a
    missing z unit or a 3D axes turned off fails."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def figure(zlabel, off=False):
        fig = plt.figure()
        ax = fig.add_subplot(projection="3d")
        ax.plot([0, 1], [0, 1], [0, 1])
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel(zlabel)
        ax.set_title("cameras")
        if off:
            ax.set_axis_off()
        return fig

    assert _audit_problems(figure("z [m]"), tmp_path, monkeypatch) == []
    assert _audit_problems(figure("height"), tmp_path, monkeypatch) == [
        "'cameras': z label 'height' has no [unit]"]
    problems = _audit_problems(figure("z [m]", off=True), tmp_path, monkeypatch)
    assert len(problems) == 1 and "turned off" in problems[0]
    plt.close("all")


def test_the_budget_counts_the_lesser_of_wall_and_cpu_time(tmp_path):
    """A kernel that sleeps spends wall time and no CPU time: what the busy machine's other
    jobs take from a chapter is not charged to it; where the CPU time cannot be read, the wall
    time is."""
    ex = _load("execute_notebooks")
    assert ex.charged_seconds(10.0, 3.0) == 3.0 and ex.charged_seconds(3.0, 10.0) == 3.0
    assert ex.charged_seconds(5.0, None) == 5.0
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell("import time\ntime.sleep(2.0)"),
                nbformat.v4.new_code_cell("t = time.process_time()\n"
                                          "while time.process_time() - t < 0.5:\n    pass")]
    path = tmp_path / "01_sleep.ipynb"
    nbformat.write(nb, path)
    wall, cpu, _ = ex.run(path, tmp_path / "out", fast=True)
    assert wall > 2.5 and 0.5 <= cpu < wall - 1.5, (wall, cpu)
