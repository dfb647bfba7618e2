"""Modules and functions stay a size a reader can hold (issue 21): every module of the four
packages has at most 400 lines, and every function at most 80, but for the long functions
listed here (not yet split where a reader would stop). Pure text and AST: no JAX program."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ftibvs_jax", "sweeps", "tuning", "falsify")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80
# known to be longer (each still one reader's unit, or left to split): file:function. An entry
# that is no longer long fails the test, so the list only shrinks.
LONG = {"ftibvs_jax/validation.py:_checks"}   # one flat list of the checks, in the order they are reported


def _files(root: Path = ROOT):
    return [p for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))]


def sizes(root: Path = ROOT) -> tuple[dict, dict]:
    """({file: lines} over MAX_MODULE_LINES, {file:function: lines} over MAX_FUNCTION_LINES)."""
    big, long = {}, {}
    for p in _files(root):
        text = p.read_text()
        rel = p.relative_to(root).as_posix()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            big[rel] = len(text.splitlines())
        for node in ast.walk(ast.parse(text, rel)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f"{rel}:{node.name}"] = n
    return big, long


def test_modules_and_functions_stay_small():
    big, long = sizes()
    assert big == {}, f"modules over {MAX_MODULE_LINES} lines: {big}"
    new = {k: v for k, v in long.items() if k not in LONG}
    assert new == {}, f"functions over {MAX_FUNCTION_LINES} lines (split them where a reader would stop): {new}"
    assert LONG <= set(long), f"no longer long (remove from LONG): {sorted(LONG - set(long))}"
    assert len(_files()) > 60


def test_the_size_check_sees_a_long_module_and_function(tmp_path):
    (tmp_path / "sweeps").mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "sweeps" / "m.py").write_text("def f():\n" + body + "\n" * MAX_MODULE_LINES)
    big, long = sizes(tmp_path)
    assert big == {"sweeps/m.py": MAX_MODULE_LINES + MAX_FUNCTION_LINES + 1}
    assert long == {"sweeps/m.py:f": MAX_FUNCTION_LINES + 1}
