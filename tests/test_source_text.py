"""The package's source text: no control characters (a TAB inside a raw docstring's maths, as
``\\t`` typed into a non-raw string becomes, breaks the rendered formula)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "nerf_edu"
FILES = sorted(ROOT.rglob("*.py")) + sorted(ROOT.rglob("*.cpp"))


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_tabs_or_control_characters(path):
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        bad = [hex(ord(ch)) for ch in line if ord(ch) < 32]
        assert not bad, f"{path.name}:{number} holds control character(s) {bad}: {line!r}"


PROJECT = ROOT.parent
TEXT = [p for part in ("nerf_edu", "tests", "chapters", "book", ".ci") for p in
        sorted((PROJECT / part).rglob("*")) if p.is_file() and "_build" not in p.parts
        and p.suffix in (".py", ".md", ".ipynb", ".yml", ".toml", ".cpp", "")
        and "__pycache__" not in p.parts] + [PROJECT / "README.md", PROJECT / "pyproject.toml"]


#: Names of design notes and scratch folders that live outside the repository (assembled, so
#: that this file does not spell them itself).
OUTSIDE = tuple(stem + ".md" for stem in ("DESIGN", "STYLE")) + ("/" + "work/", "tmp" + "-notes")


@pytest.mark.parametrize("path", TEXT, ids=lambda p: str(p.relative_to(PROJECT)))
def test_the_project_cites_nothing_outside_it(path):
    """The architecture is written down in book/architecture.md; no file points at design notes
    or scratch folders that live outside the repository (the reference data in ../shared/data
    is read, never cited as documentation)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    for outside in OUTSIDE:
        assert outside not in text, f"{path.relative_to(PROJECT)} cites {outside!r}"


def _imports(path):
    import ast

    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


def test_imports_follow_the_architecture():
    """book/architecture.md: the config never builds a model (no config -> models cycle), the
    avatar trainer stands on the run machinery, not on the NeRF trainer, no trainer imports
    the tracker (nor the tracker a trainer), and no private name crosses a package boundary."""
    config = dict(_imports(ROOT / "train" / "config.py"))
    assert "nerf_edu.train.models" not in config
    for path in (ROOT / "avatar").glob("*.py"):  # the avatar stands on the run layer only
        modules = dict(_imports(path))
        assert not [m for m in modules if m.startswith("nerf_edu.train")], path.name
        assert not any(n in ("train", "trainer") for m, names in modules.items()
                       if m == "nerf_edu" for n in names), path.name
    for path in ROOT.rglob("*.py"):  # the tracker writes INSTA folders; training reads them,
        part = path.relative_to(ROOT).parts[0]  # whoever wrote them: only the CLI, the
        if part in ("track", "cli.py", "bench"):  # benchmarks and the tracker itself use it
            continue
        assert not [m for m in dict(_imports(path)) if m.startswith("nerf_edu.track")], \
            path.relative_to(ROOT)
    for path in (ROOT / "track").glob("*.py"):  # the tracker stands on the avatar's writer
        modules = dict(_imports(path))  # and model, never on a trainer
        assert not [m for m in modules if m.startswith(("nerf_edu.train", "nerf_edu.run",
                                                          "nerf_edu.avatar.train"))], path.name
    for path in (ROOT / "run").glob("*.py"):  # the run layer knows no model and no trainer
        modules = dict(_imports(path))
        assert not [m for m in modules if m.startswith(("nerf_edu.train", "nerf_edu.avatar",
                                                          "nerf_edu.fields"))], path.name
    for path in ROOT.rglob("*.py"):
        package = path.relative_to(ROOT).parts[0]
        for module, names in _imports(path):
            parts = module.split(".")
            if parts[0] != "nerf_edu" or len(parts) < 2 or parts[1] == package:
                continue
            private = [n for n in names if n.startswith("_")]
            assert not private, f"{path.relative_to(ROOT)} imports {private} from {module}"


def test_benchmarks_train_through_the_trainer():
    """No third loop: the figures of trained fields (Fig. 2, Chapter 5, log2 T, bench skip)
    drive the trainer's runs; their modules hold no optimiser and take no optimiser step."""
    import ast

    for name in ("grids.py", "skip.py"):
        tree = ast.parse((ROOT / "bench" / name).read_text())
        optimisers = [n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)
                      and n.attr in ("optim", "zero_grad")]
        steps = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
                 and isinstance(n.func, ast.Attribute) and n.func.attr == "step"]
        assert not optimisers and not steps, (name, optimisers, len(steps))
    assert "Training" in (ROOT / "bench" / "grids.py").read_text()
