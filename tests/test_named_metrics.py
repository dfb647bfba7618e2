"""The running metrics are read by name: ``Running.mins`` [5] and ``Running.ints`` [12] keep
their stored order (chunk files and archives hold these arrays), and every reader outside
``ftibvs_jax/metrics.py``, the module that defines the order, goes through
``metrics.column`` / ``Running.get``. Pure NumPy and AST: no rollout is compiled."""
import ast
from pathlib import Path

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import metrics

ROOT = Path(__file__).resolve().parents[1]
# the readers of the running metrics: the packages and the benchmarks (tests may index by
# position, to check the accessor against the stored order)
SCANNED = ("ftibvs_jax", "sweeps", "tuning", "falsify", "benchmarks")
DEFINING = {Path("ftibvs_jax/metrics.py")}
STORED = ("mins", "ints")
ORDER_LISTS = ("MARGIN_NAMES", "MIN_KEYS", "INT_KEYS", "PENALTY_NAMES")

# The stored order (file formats: a sweep's chunks, tuning info, archives): name -> position.
STORED_ORDER = {
    "boundary": ("mins", 0), "fov": ("mins", 1), "leader": ("mins", 2), "obstacle": ("mins", 3),
    "occlusion": ("mins", 4),
    "ise_m": ("ints", 0), "ise_n": ("ints", 1), "iae_m": ("ints", 2), "iae_n": ("ints", 3),
    "itae_m": ("ints", 4), "itae_n": ("ints", 5), "effort": ("ints", 6), "rate": ("ints", 7),
    "pen_boundary": ("ints", 8), "pen_fov": ("ints", 9), "pen_leader": ("ints", 10), "pen_obstacle": ("ints", 11),
}


def _stored(node) -> bool:
    """Whether an expression is a stored metric array: ``x.mins``, ``mins``, ``d["mins"]``,
    or a call on one (``np.asarray(x.mins)``)."""
    if isinstance(node, ast.Attribute):
        return node.attr in STORED
    if isinstance(node, ast.Name):
        return node.id in STORED
    if isinstance(node, ast.Subscript):
        return isinstance(node.slice, ast.Constant) and node.slice.value in STORED
    if isinstance(node, ast.Call):
        return bool(node.args) and _stored(node.args[0])
    return False


def _positional(sl) -> bool:
    """Whether a subscript reads the metric axis by position: an int, a slice with bounds,
    an Ellipsis, several axes, or an ``X.index(name)``."""
    if isinstance(sl, ast.Tuple):
        return True
    if isinstance(sl, ast.Constant):
        return sl.value is Ellipsis or isinstance(sl.value, int)
    if isinstance(sl, ast.Slice):
        return any(p is not None for p in (sl.lower, sl.upper, sl.step))
    if isinstance(sl, ast.UnaryOp):
        return _positional(sl.operand)
    return any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "index"
               for n in ast.walk(sl))


def positional_reads(root: Path = ROOT) -> list:
    """'path:line: code' of every positional read of mins / ints, and every use of an order
    list's ``.index``, outside the defining module."""
    out = []
    for pkg in SCANNED:
        for p in sorted((root / pkg).rglob("*.py")):
            rel = p.relative_to(root)
            if rel in DEFINING:
                continue
            src = p.read_text()
            for node in ast.walk(ast.parse(src, str(p))):
                bad = (isinstance(node, ast.Subscript) and _stored(node.value) and _positional(node.slice)) or (
                    isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "index"
                    and isinstance(node.func.value, (ast.Name, ast.Attribute))
                    and getattr(node.func.value, "id", getattr(node.func.value, "attr", None)) in ORDER_LISTS)
                if bad:
                    out.append(f"{rel}:{node.lineno}: {ast.get_source_segment(src, node)}")
    return out


def test_no_positional_read_of_the_running_metrics_outside_metrics():
    assert positional_reads() == [], "read them by name: metrics.column(values, name) or Running.get(name)"


@pytest.mark.parametrize("code", [
    "def f(run):\n    return run.mins[..., 2]\n",
    "def f(info):\n    return np.asarray(info['ints'])[:, 0]\n",
    "def f(run):\n    return run.ints[:4].sum()\n",
    "def f(run):\n    return run.mins[..., MIN_KEYS.index('fov')]\n",
    "def f():\n    return metrics.INT_KEYS.index('ise_m')\n",
])
def test_the_scan_sees_a_positional_read(tmp_path, code):
    for pkg in SCANNED:
        (tmp_path / pkg).mkdir()
    (tmp_path / "sweeps" / "x.py").write_text("import numpy as np\n" + code)
    (tmp_path / "ftibvs_jax" / "metrics.py").write_text("def g(run):\n    return run.mins[..., 0]\n")  # allowed
    assert {r.split(":")[0] for r in positional_reads(tmp_path)} == {"sweeps/x.py"}


def test_a_batch_mask_or_a_name_is_not_positional(tmp_path):
    for pkg in SCANNED:
        (tmp_path / pkg).mkdir()
    (tmp_path / "sweeps" / "x.py").write_text(
        "def f(run, ok, chunk):\n    return run.mins[ok], chunk['mins'], metrics.column(run, 'fov'), run.ints[:]\n")
    assert positional_reads(tmp_path) == []


def _random_running(rng, shape=(3, 2)):
    r = lambda *s: rng.normal(size=shape + s)
    return fj.Running(mins=r(5), ints=r(12), peaks=r(2), settle=np.abs(r(2)), final_error=r(2),
                      n_ok=rng.integers(0, 5, size=shape))


def test_the_accessor_reads_the_stored_order():
    """Every named metric is where the files have always stored it, read the same through
    Running.get, metrics.column (a Running, a mapping such as a chunk, the bare array) and
    metrics.named; a wrong name or array is refused."""
    assert set(STORED_ORDER) == set(metrics.MARGIN_NAMES + metrics.INT_KEYS)
    run = _random_running(np.random.default_rng(0))
    chunk = {"mins": run.mins, "ints": run.ints}
    named = metrics.named(run, 0.01)
    for name, (field, i) in STORED_ORDER.items():
        assert metrics.position(name) == (field, i)
        old = getattr(run, field)[..., i]
        for got in (run.get(name), metrics.column(run, name), metrics.column(chunk, name),
                    metrics.column(getattr(run, field), name)):
            np.testing.assert_array_equal(got, old)
        key = f"min_{name}" if field == "mins" else name
        np.testing.assert_array_equal(named[key], old)
        if field == "mins":
            np.testing.assert_array_equal(run.get(key), old)
    with pytest.raises(KeyError, match="unknown running metric 'ise'"):
        run.get("ise")
    with pytest.raises(ValueError, match=r"\[\.\.\., 12\] ints array; got shape \(3, 5\)"):
        metrics.column(np.zeros((3, 5)), "ise_m")


def test_the_recheck_by_name_flags_as_the_positional_one():
    """sweeps.recheck.near_margin (status names -> margin names) against its former
    positional form, on random margins and every status code."""
    from sweeps.recheck import near_margin

    def old(status, mins, delta):
        m = np.asarray(mins, np.float64) / np.asarray(metrics.MARGIN_SCALES)
        m = np.where(np.isnan(m), -np.inf, m)
        ok = status == 0
        near = np.zeros(status.shape, bool)
        near[ok] = m[ok].min(axis=1) < delta
        for i in np.flatnonzero(~ok):
            j = {2: 1, 3: 0, 4: 2, 5: 3, 6: 4}.get(int(status[i]))
            near[i] = True if j is None else bool(np.min(np.delete(m[i], j)) < delta)
        return near

    rng = np.random.default_rng(1)
    status = np.tile(np.arange(len(fj.STATUS_NAMES)), 40)
    mins = rng.uniform(-0.5, 3.0, size=(status.size, 5)) * np.asarray(metrics.MARGIN_SCALES)
    mins[::7, 3] = np.nan
    for delta in (0.2, 1.0):
        got = near_margin(status, mins, delta)
        np.testing.assert_array_equal(got, old(status, mins, delta))
        assert 0 < got.sum() < got.size
