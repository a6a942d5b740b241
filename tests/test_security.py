"""Security properties of the package's source, checked on its syntax tree (issue 7):
checkpoints and caches load with ``torch.load(weights_only=True)`` only, nothing is unpickled,
no shell command is built (benchmarks start processes from argument lists only), ``np.load``
never allows pickles."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "nerf_edu"
SOURCES = sorted(PACKAGE.rglob("*.py"))


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node, ast.unparse(node.func)


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name:
            return ast.literal_eval(kw.value) if isinstance(kw.value, ast.Constant) else kw.value
    return None


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_source_loads_nothing_unsafely(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
            banned = {"pickle", "dill", "cloudpickle", "marshal", "shelve", "subprocess"}
            if path.parent.name == "bench":  # benchmarks start a second process (a training
                banned.discard("subprocess")  # beside a viewer) from an argument list
            assert not banned & {n.split(".")[0] for n in names}, \
                f"{path}:{node.lineno}: imports {names}"
    for call, name in _calls(tree):
        where = f"{path}:{call.lineno}: {name}"
        if name.endswith("torch.load"):
            assert _keyword(call, "weights_only") is True, where
        if name in ("np.load", "numpy.load"):
            assert _keyword(call, "allow_pickle") is False, where
        assert name not in ("os.system", "os.popen", "eval", "exec", "os.execv", "os.execvp",
                            "os.spawnl", "os.spawnv"), where
        assert _keyword(call, "shell") is not True, where
        if name.startswith("subprocess."):  # an argument list, never a command string
            assert call.args and not isinstance(call.args[0], ast.Constant | ast.JoinedStr), where


def test_the_check_sees_the_loads_it_guards():
    """The scan is not vacuous: the package does call torch.load and np.load."""
    text = "\n".join(p.read_text() for p in SOURCES)
    assert text.count("torch.load(") >= 2 and "np.load(" in text
