"""The package's layout: functions that read in one screen."""

from __future__ import annotations

import ast
import fnmatch
from pathlib import Path

import sb3_latent

PACKAGE = Path(sb3_latent.__file__).parent
#: lines from the ``def`` line to the function's last line, docstring and signature included
MAX_LINES = 80
#: argparse set-up reads as a list of flags however long it is
PARSER_NAMES = ("add_parser", "add_parsers", "add_*_arguments", "build_parser")
PARSER_CALLS = {"add_argument", "add_parser", "add_subparsers", "add_argument_group",
                "add_mutually_exclusive_group", "set_defaults"}  # fmt: skip


def _is_parser_call(node: ast.AST) -> bool:
    return isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in PARSER_CALLS


def is_argparse_setup(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """Named as a parser builder, or most of its statements are calls such as ``parser.add_argument(...)``."""
    if any(fnmatch.fnmatchcase(fn.name, pattern) for pattern in PARSER_NAMES):
        return True
    statements = [s for s in ast.walk(fn) if isinstance(s, ast.stmt) and s is not fn]
    calls = [s for s in statements if isinstance(s, (ast.Expr, ast.Assign)) and _is_parser_call(s.value)]
    return len(calls) > len(statements) / 2


def long_functions(root: Path = PACKAGE, max_lines: int = MAX_LINES) -> list[str]:
    """``path:line name (N lines)`` of every function or method over ``max_lines``, argparse set-up excepted."""
    found = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            n_lines = node.end_lineno - node.lineno + 1
            if n_lines > max_lines and not is_argparse_setup(node):
                found.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({n_lines} lines)")
    return found


def test_no_function_over_80_lines_except_argparse_setup():
    assert long_functions() == [], "split these into named steps (small helpers in the same module)"


def test_the_checker_finds_a_long_function_and_spares_parser_setup(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(85))
    flags = "".join(f"    p.add_argument('--f{i}')\n" for i in range(85))
    (pkg / "m.py").write_text(f"def long():\n{body}\n\ndef short():\n    return 1\n\n\n"
                              f"def add_flags(p):\n{flags}\n\ndef add_parser(sub):\n{body}")  # fmt: skip
    assert long_functions(pkg) == ["pkg/m.py:1 long (86 lines)"]
