"""The dependency rule: ``sfpnet_jax`` never imports the commands (``experiments``), the
scripts or the tests, and every library module imports on its own (no import cycles)."""

import ast
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
LIBRARY = REPO / "sfpnet_jax"
FORBIDDEN = {"experiments", "scripts", "tests"}


def library_modules() -> list[str]:
    names = []
    for path in sorted(LIBRARY.rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def imported_names(tree: ast.AST) -> list[tuple[int, str]]:
    """Absolute module names imported anywhere in ``tree`` (function bodies included)."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def test_library_never_imports_commands_scripts_or_tests():
    bad = []
    for path in sorted(LIBRARY.rglob("*.py")):
        for line, name in imported_names(ast.parse(path.read_text(), str(path))):
            if name.split(".")[0] in FORBIDDEN:
                bad.append(f"{path.relative_to(REPO)}:{line}: import {name}")
    assert not bad, "\n".join(bad)


def test_the_rule_checker_sees_imports_inside_functions():
    tree = ast.parse("def f():\n    from experiments import common\nimport scripts.x\n")
    assert sorted(n for _, n in imported_names(tree)) == ["experiments", "scripts.x"]


CHECK = r"""
import importlib, sys, traceback
failed = []
for name in sys.argv[1:]:
    for m in [m for m in sys.modules if m == "sfpnet_jax" or m.startswith("sfpnet_jax.")]:
        del sys.modules[m]           # each module first, on its own: a cycle cannot hide
    try:
        importlib.import_module(name)
    except Exception:
        failed.append(name + ":\n" + traceback.format_exc(limit=3))
print("\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_library_module_imports_first():
    modules = library_modules()
    assert "sfpnet_jax.train.loop" in modules and "sfpnet_jax.data.pipeline" in modules
    res = subprocess.run([sys.executable, "-c", CHECK, *modules], cwd=REPO, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
