"""The package's measurable layout rules (docs/design.md, *Layers*): what a refactor must keep.

- no function in ``torchrl_nsg/`` longer than 150 lines;
- ``torch.compiler.is_compiling`` called in one module only (``_tracing.py``);
- ``torchrl_nsg/experiments/`` at most 5000 lines, and every class there an experiment's config
  (a dataclass whose name ends in ``Config``);
- no module outside ``experiments/`` imports from it.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "torchrl_nsg"


def _modules() -> dict[Path, ast.Module]:
    return {p: ast.parse(p.read_text(encoding="utf-8")) for p in sorted(PACKAGE.rglob("*.py"))}


def test_no_function_over_150_lines() -> None:
    long = [
        f"{p.relative_to(PACKAGE)}:{n.name} ({n.end_lineno - n.lineno + 1})"
        for p, tree in _modules().items()
        for n in ast.walk(tree)
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
        and n.end_lineno - n.lineno + 1 > 150
    ]
    assert long == []


def test_is_compiling_in_one_module() -> None:
    users = [p.name for p in PACKAGE.rglob("*.py") if "is_compiling" in p.read_text("utf-8")]
    assert users == ["_tracing.py"]


def test_experiments_hold_configs_and_drivers_only() -> None:
    exp = PACKAGE / "experiments"
    lines = sum(len(p.read_text("utf-8").splitlines()) for p in exp.glob("*.py"))
    assert lines <= 5000, lines
    others = []
    for p, tree in _modules().items():
        if p.parent != exp:
            continue
        for n in tree.body:
            if isinstance(n, ast.ClassDef):
                is_dataclass = any(
                    "dataclass" in ast.unparse(d) for d in n.decorator_list
                )  # @dataclass, @dataclass(frozen=True), @dataclasses.dataclass
                if not (is_dataclass and n.name.endswith("Config")):
                    others.append(f"{p.name}:{n.name}")
    assert others == []


def test_library_does_not_import_experiments() -> None:
    bad = []
    for p, tree in _modules().items():
        if "experiments" in p.relative_to(PACKAGE).parts:
            continue
        for n in ast.walk(tree):
            names = []
            if isinstance(n, ast.ImportFrom) and n.module:
                names = [n.module]
            elif isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            bad += [f"{p.relative_to(PACKAGE)}: {m}" for m in names if "experiments" in m]
    assert bad == []
