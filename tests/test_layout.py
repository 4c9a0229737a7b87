"""The code's shape, checked: sizes a reader can hold, no private reach-ins across
modules, no scheme flags, no threads in the pure packages (CONVENTIONS.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controller", "plant_sim", "protocols", "hil")
MAX_MODULE_LINES = 900
MAX_CLASS_LINES = 500


def _modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_module_and_class_is_small_enough_to_read(path: Path) -> None:
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_MODULE_LINES, f"{lines} lines"
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.ClassDef):
            n = (node.end_lineno or node.lineno) - node.lineno + 1
            assert n <= MAX_CLASS_LINES, f"class {node.name}: {n} lines"


def _own_names(tree: ast.Module) -> set[str]:
    """Every private name a module defines: its functions, classes, methods, and the
    attributes it assigns (on self or elsewhere)."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        if (
            isinstance(node, ast.Assign)
            and any(getattr(t, "id", "") == "__slots__" for t in node.targets)
            and isinstance(node.value, ast.Tuple | ast.List)
        ):
            names.update(str(getattr(e, "value", "")) for e in node.value.elts)
    return names


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_reaches_into_another_modules_private_names(path: Path) -> None:
    """``x._name`` is allowed only where ``_name`` is this module's own (a class of the
    module touching its own kind's state), never a name another module defines."""
    tree = _tree(path)
    own = _own_names(tree)
    bad = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and getattr(node.func, "id", "") in ("getattr", "setattr", "hasattr")
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[1].value, str)
        ):
            name = node.args[1].value
            if name.startswith("_") and not name.startswith("__") and name not in own:
                bad.append(f"line {node.lineno}: {ast.unparse(node)}")
            continue
        if not isinstance(node, ast.Attribute):
            continue
        name = node.attr
        if not name.startswith("_") or name.startswith("__"):
            continue
        base = node.value
        if isinstance(base, ast.Name) and base.id in ("self", "cls"):
            continue
        if isinstance(base, ast.Call) and getattr(base.func, "id", "") == "super":
            continue
        if name in own:
            continue
        bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    assert not bad, "private names of other modules: " + "; ".join(bad)


def test_no_scheme_flag_and_no_threads_in_the_controller() -> None:
    """One class per scheme (no ``if self.robust``), and the pure maths starts no
    thread: background jobs run on an executor its owner injects. A lock is allowed (a
    cache the owner's threads share, controller/memo.py) and so are the types of the
    injected executor; nothing else of threading or concurrent.futures is."""
    for path in sorted((ROOT / "controller").rglob("*.py")):
        text = path.read_text()
        assert "self.robust" not in text, path
        assert "ThreadPoolExecutor" not in text, path
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
                assert not any(n.split(".")[0] in ("threading", "_thread") for n in names), (
                    path,
                    names,
                )
                assert "concurrent.futures" not in names, path
            elif isinstance(node, ast.ImportFrom) and node.module in ("threading", "_thread"):
                got = {a.name for a in node.names}
                assert got <= {"Lock", "RLock"}, (path, got)
            elif isinstance(node, ast.ImportFrom) and node.module == "concurrent.futures":
                got = {a.name for a in node.names}  # the injected executor's types only
                assert got <= {"Executor", "Future"}, (path, got)


#: Calls that start a long-lived process or a network namespace: a test that makes one
#: waits on wall time beside it, so it must be marked ``wallclock`` (tests/conftest.py).
PROCESS_STARTERS = frozenset({"Popen", "private_namespace", "plant_and_vehicle", "bench_can"})


def _is_wallclock_mark(node: ast.expr) -> bool:
    """``pytest.mark.wallclock``, alone or in a list."""
    if isinstance(node, ast.List | ast.Tuple):
        return any(_is_wallclock_mark(e) for e in node.elts)
    return isinstance(node, ast.Attribute) and node.attr == "wallclock"


def _starts_a_process(fn: ast.FunctionDef) -> bool:
    for node in ast.walk(fn):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in PROCESS_STARTERS:
                return True
    return False


def test_every_test_that_starts_a_process_or_a_namespace_is_marked_wallclock() -> None:
    """Run in parallel (scripts/check), such tests share one worker and run one at a
    time; a test that starts one unmarked would run beside another and slow both."""
    unmarked = []
    for path in sorted((ROOT / "tests").rglob("test_*.py")):
        tree = _tree(path)
        module_marked = any(
            isinstance(node, ast.Assign)
            and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets)
            and _is_wallclock_mark(node.value)
            for node in tree.body
        )
        for node in tree.body:
            if not isinstance(node, ast.FunctionDef) or not node.name.startswith("test"):
                continue
            marked = module_marked or any(_is_wallclock_mark(d) for d in node.decorator_list)
            if _starts_a_process(node) and not marked:
                unmarked.append(f"{path.relative_to(ROOT)}::{node.name}")
    assert not unmarked, "start a process or namespace but are not marked wallclock: " + (
        ", ".join(unmarked)
    )
