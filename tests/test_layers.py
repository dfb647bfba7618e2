"""The floors of docs/design.md §2 hold: the import-linter contracts of pyproject.toml
(layers, the model's purity, the toolbox apart from the model, the studies independent
but for the shared spec language, no cycles between siblings) and no import cycle between
any two modules of the four packages, counting the imports inside functions (an AST walk:
an in-function import hides a cycle from Python's import machinery, not from this)."""
import ast
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ftibvs_jax", "sweeps", "tuning", "falsify")


def modules(root: Path = ROOT) -> dict:
    """{dotted name: (file, is a package)} of every module of the four packages."""
    out = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            parts = list(p.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


def import_graph(root: Path = ROOT) -> dict:
    """{module: {project modules it imports}} from every import statement, at any depth
    (module level, functions, methods). ``from a import b`` names the module ``a.b`` when
    there is one, else ``a``; an import of a module's own parent package is not an edge
    (Python has run the parent before the child)."""
    mods = modules(root)

    def owner(name):                    # the longest project module a dotted name starts with
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    graph = {}
    for name, (path, is_pkg) in mods.items():
        here = name if is_pkg else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(owner(a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                for a in node.names:
                    sub = owner(f"{base}.{a.name}")
                    deps.add(sub if sub != owner(base) else owner(base))
        parents = {name.rsplit(".", i)[0] for i in range(1, name.count(".") + 1)}
        graph[name] = {d for d in deps if d and d != name and d not in parents}
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
                on.discard(comp[-1])
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_counting_in_function_imports():
    graph = import_graph()
    assert len(graph) > 60 and "ftibvs_jax.study.progress" in graph["ftibvs_jax.api"]
    assert cycles(graph) == []


def test_the_cycle_check_sees_an_in_function_import(tmp_path):
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "sweeps" / "a.py").write_text("from . import b\n")
    (tmp_path / "sweeps" / "b.py").write_text("def f():\n    from .a import x\n")
    assert cycles(import_graph(tmp_path)) == [["sweeps.a", "sweeps.b"]]


def _lint(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` (no cache folder written) on the tree at ``root``, in a fresh process
    whose first path entry is ``root``."""
    assert importlib.util.find_spec("importlinter"), "import-linter is missing: pip install -e '.[test]'"
    script = ("import sys; sys.path.insert(0, '.'); from importlinter.cli import lint_imports; "
              "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))")
    return subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=300)


def test_import_linter_contracts_are_kept():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "5 kept, 0 broken" in r.stdout


def test_import_linter_fails_on_a_forbidden_import(tmp_path):
    """A copy of the tree in which a model module imports the toolbox (inside a function)
    breaks the contracts."""
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    kin = tmp_path / "ftibvs_jax" / "kinematics.py"
    kin.write_text(kin.read_text() + "\n\ndef _report():\n    from .study import progress  # noqa: F401\n")
    r = _lint(tmp_path)
    assert r.returncode == 1 and "ftibvs_jax.kinematics -> ftibvs_jax.study" in r.stdout, r.stdout[-3000:]


def test_every_module_is_on_a_floor_and_the_model_lists_are_equal():
    """A module missing from the layers contract escapes every rule (import-linter checks
    only the modules it names): each module of ftibvs_jax is on one floor, and the three
    contracts that list the model's modules list the same ones (TOML has no variables)."""
    import tomllib
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    layers = next(c for c in contracts if c["type"] == "layers")["layers"]
    floors = [[m.strip() for m in layer.split(":")] for layer in layers]
    placed = [m for floor in floors for m in floor]
    assert len(placed) == len(set(placed)), "a module is on two floors"
    top = {name.split(".")[1] for name in modules() if name.startswith("ftibvs_jax.")}
    missing = sorted(f"ftibvs_jax.{m}" for m in top if f"ftibvs_jax.{m}" not in placed)
    assert missing == [], f"not on any floor of pyproject.toml's layers contract: {missing}"
    model = next(f for f in floors if "ftibvs_jax.sim" in f)
    pure = next(c for c in contracts if c["type"] == "forbidden" and "ftibvs_jax.sim" in c["source_modules"])
    apart = next(c for c in contracts if c["type"] == "forbidden" and c["source_modules"] == ["ftibvs_jax.study"])
    assert sorted(pure["source_modules"]) == sorted(apart["forbidden_modules"]) == sorted(
        m for m in model if m != "ftibvs_jax.study")
