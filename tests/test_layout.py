"""The package's shape: module and function sizes, and tests that mirror the subpackages."""

import ast
from pathlib import Path

import mpchgg_jax

PACKAGE = Path(mpchgg_jax.__file__).parent
TESTS = Path(__file__).parent


def _modules():
    return sorted(PACKAGE.rglob("*.py"))


def test_no_module_over_400_lines():
    long = {str(p.relative_to(PACKAGE)): n for p in _modules() if (n := len(p.read_text().splitlines())) > 400}
    assert not long, f"modules over 400 lines: {long}"


def test_long_functions_say_why():
    unexplained = []
    for p in _modules():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if node.end_lineno - node.lineno + 1 > 80 and "Long because" not in (ast.get_docstring(node) or ""):
                    unexplained.append(f"{p.relative_to(PACKAGE)}:{node.lineno} {node.name}")
    assert not unexplained, f"functions over 80 lines without 'Long because' in the docstring: {unexplained}"


def test_the_papers_pieces_are_where_their_names_say():
    for piece in ("envs/reward.py", "rl/her.py", "rl/ddpg.py", "hgg/matching.py", "hgg/selection.py",
                  "mpc/solver.py", "mpc/actor.py", "eval/protocol.py"):
        assert (PACKAGE / piece).is_file(), piece


def test_test_folders_mirror_subpackages():
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    folders = {p.name for p in TESTS.iterdir() if p.is_dir() and not p.name.startswith((".", "_"))}
    assert folders <= subpackages, f"test folders with no subpackage of that name: {folders - subpackages}"
    for core in ("envs", "rl", "hgg", "mpc", "eval"):
        assert core in folders, core
