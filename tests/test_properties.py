"""Property tests (hypothesis) of issue 13, "nothing silently wrong".

- random valid scenarios (perturbations of Case II, 3 s, float32 and float64): no NaN or
  inf in any metric, the status agrees with the event time and the ok count, and the
  gradient w.r.t. every gain is finite (float64 through the plain reverse pass, float32
  through the checkpointed one). Each dtype compiles ONE batched value-and-grad program,
  reused by every example (the examples are batches of B scenarios);
- random scenario files: a written scenario (any name, description, marks, leaf values,
  SimConfig) always reloads to the identical pytree, config and meta;
- random hostile configs and files: the loaders raise ValueError, never another type.
"""
import functools
import re
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import ftibvs_jax as fj
from ftibvs_jax.config import MAX_STEPS
from ftibvs_jax.params import SHAPES, scenario_from_dict
from ftibvs_jax.sim import MIN_KEYS, STATUS_NAMES, rollout

QUICK = settings(max_examples=40, deadline=None, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SIM = settings(max_examples=3, deadline=None, database=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --------------------------------------------------------------------------------------
# random valid scenarios: one compiled program per dtype
# --------------------------------------------------------------------------------------
BASE, BASE_CFG, _ = fj.load("case2")
# float64: the default (plain) reverse pass; float32: the checkpointed one every shipped tuning
# config uses (rematerialisation recomputes the same forward values, so it computes the same
# gradient: tests/test_core_gradients.py checks checkpointed = plain). Checkpointed, the
# float32 program compiles in ~half the time (measured, float64: 21.8 s -> 12.7 s to build).
CFG = {dt: BASE_CFG.replace(duration=3.0, record_every=0, dtype=dt, checkpoint=ck)
       for dt, ck in (("float64", False), ("float32", True))}
B = 16
GAINS = tuple(SHAPES["gains"])
N = BASE.n_obstacles
S = int(np.shape(BASE.leader.t)[0])
D = sum(int(np.prod(SHAPES["gains"][k] or (1,))) for k in GAINS) + 3 + 2 * S + 3 * N + 2


def perturbed(u: np.ndarray):
    """A batch of Case II variants from u [B, D] in [-1, 1]: gains x exp(0.7 u), follower
    pose +-(0.5 m, 0.5 m, 0.25 rad), leader speeds x exp(0.2 u) and turn rates +-0.05 rad/s,
    obstacle centres +-3 m and radii x exp(0.2 u), initial estimates. Variants that fail
    ``check_batch`` (Assumption 3 at t = 0, ...) are replaced by Case II itself."""
    batch = fj.stack([BASE] * u.shape[0])
    cols = iter(range(D))
    take = lambda n: u[:, [next(cols) for _ in range(n)]]
    g = {}
    for k in GAINS:
        v = np.asarray(getattr(batch.gains, k))
        g[k] = v * np.exp(0.7 * take(int(np.prod(v.shape[1:] or (1,)))).reshape(v.shape))
    rb = batch.robots
    f0 = np.asarray(rb.follower0) + take(3) * np.asarray([0.5, 0.5, 0.25])
    ld = batch.leader
    lv = np.asarray(ld.v) * np.exp(0.2 * take(S))
    lw = np.asarray(ld.omega) + 0.05 * take(S)
    ob = batch.obstacles
    c = np.asarray(ob.centers) + 3.0 * take(2 * N).reshape(-1, N, 2)
    r = np.asarray(ob.radii) * np.exp(0.2 * take(N))
    est = take(2)
    out = batch.replace(
        gains=batch.gains.replace(**g),
        robots=rb.replace(follower0=f0, h_hat0=np.asarray(rb.h_hat0) * np.exp(0.3 * est[:, 0]),
                          vartheta_hat0=np.asarray(rb.vartheta_hat0) + 0.1 * est[:, 1]),
        leader=ld.replace(v=lv, omega=lw), obstacles=ob.replace(centers=c, radii=r))
    ok = fj.check_batch(out, CFG["float64"]) == ""
    return jax.tree_util.tree_map(lambda a, b: np.where(ok.reshape((-1,) + (1,) * (a.ndim - 1)), a, b),
                                  out, batch), ok


def _cost(gains, sc, cfg):
    """Per-scenario tracking + penalty cost summed over the batch (log1p keeps float32 finite)."""
    def one(s, gn):
        st, run, _ = rollout(s.replace(gains=gn), cfg)
        return jnp.sum(jnp.log1p(run.ints)) + 1e-3 * jnp.sum(run.final_error ** 2), (st, run)
    c, aux = jax.vmap(one)(sc, gains)
    return jnp.sum(c), aux


@functools.lru_cache(maxsize=None)
def program(dtype):
    """The compiled batched value-and-grad program of one dtype (compiled once; XLA backend
    optimisation off: it halves the compile time of this test-only program)."""
    cfg = CFG[dtype]
    sc, _ = perturbed(np.zeros((B, D)))
    fn = jax.jit(jax.value_and_grad(functools.partial(_cost, cfg=cfg), has_aux=True))
    return fn.lower(sc.gains, sc).compile(compiler_options={"xla_backend_optimization_level": 0})


def run(dtype, u):
    sc, ok = perturbed(u)
    (cost, (st, metrics)), grads = program(dtype)(sc.gains, sc)
    return jax.device_get((cost, st, metrics, grads)), ok


U = hnp.arrays(np.float64, (B, D), elements=st.floats(-1.0, 1.0, width=32))


def check_metrics(dtype, st, m):
    cfg = CFG[dtype]
    status, t_ev, n_ok = np.asarray(st.status), np.asarray(st.event_time), np.asarray(m.n_ok)
    assert set(status.tolist()) <= set(range(len(STATUS_NAMES)))
    ok = status == 0
    # status <-> event time <-> number of ok instants
    assert np.all(np.isnan(t_ev) == ok), (status, t_ev)
    assert np.all(n_ok[ok] == cfg.n_control)
    bad = ~ok
    assert np.all((t_ev[bad] >= 0) & (t_ev[bad] < cfg.duration))
    np.testing.assert_array_equal(n_ok[bad], np.round(t_ev[bad] / cfg.control_period).astype(int))
    assert np.all(n_ok >= 1)  # a valid scenario is ok at t = 0
    for name in ("ints", "peaks", "settle", "final_error"):
        a = np.asarray(getattr(m, name))
        assert np.all(np.isfinite(a)), (name, a)
    mins = np.asarray(m.mins)
    assert not np.any(np.isnan(mins))
    for k in ("leader", "boundary", "fov", "obstacle"):  # occlusion is inf with no obstacle in (0, 1)
        assert np.all(np.isfinite(mins[:, MIN_KEYS.index(k)])), k
    assert np.all(np.isfinite(np.asarray(m.rms_error(cfg.control_period))))
    return status


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@SIM
@given(u=U)
def test_random_valid_scenarios_metrics_and_status(dtype, u):
    (cost, st, m, _), ok = run(dtype, u)
    assert np.isfinite(cost)
    check_metrics(dtype, st, m)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@SIM
@given(u=U)
def test_random_valid_scenarios_finite_gradients(dtype, u):
    (_, st, _, grads), _ = run(dtype, u)
    for k in GAINS:
        g = np.asarray(getattr(grads, k))
        assert np.all(np.isfinite(g)), (k, g, np.asarray(st.status))
    # the state the rollout ends in is finite too (the run is frozen at its first event)
    for leaf in jax.tree_util.tree_leaves((st.leader, st.follower, st.ctrl)):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_gradient_finite_through_failures_in_a_batch():
    """A batch with a failing scenario (the leader turns 0.6 rad/s faster: out of the FOV at
    1.29 s): the batch cost has a finite gradient w.r.t. every gain and the failing scenario
    does not change the others' gradients. (Was tests/test_core_gradients.py's jacrev of its
    own B = 2 program, ~20 s of compile; here the float64 program of the examples above.)"""
    bad = BASE.replace(leader=BASE.leader.replace(omega=BASE.leader.omega + 0.6))
    batch, same = fj.stack([BASE, bad] + [BASE] * (B - 2)), fj.stack([BASE] * B)
    (_, (st, _)), grads = jax.device_get(program("float64")(batch.gains, batch))
    status = np.asarray(st.status)
    assert status[1] != 0 and np.all(status[[0] + list(range(2, B))] == 0), status
    for k in GAINS:
        assert np.all(np.isfinite(np.asarray(getattr(grads, k)))), k
    assert np.any(np.asarray(grads.K1)[1] != 0)            # the failing run has a gradient up to its event
    # the same compiled program on a failure-free batch of the same shape
    _, ok = jax.device_get(program("float64")(same.gains, same))
    for k in GAINS:
        np.testing.assert_allclose(np.asarray(getattr(grads, k))[0], np.asarray(getattr(ok, k))[0], rtol=1e-12)


def test_the_perturbations_cover_failures_and_obstacles():
    """The generator is not vacuous: the variants are valid, the obstacle gains matter and
    some variants fail within the 3 s (so the status checks above are exercised)."""
    statuses = []
    for seed in range(3):
        u = np.random.default_rng(seed).uniform(-1, 1, (B, D))
        (_, st, m, grads), ok = run("float64", u)
        assert ok.mean() > 0.5
        assert np.mean(np.asarray(grads.k1) != 0) > 0.5  # the obstacle terms are active
        statuses += check_metrics("float64", st, m).tolist()
    assert 0 < np.count_nonzero(statuses) < len(statuses), np.bincount(statuses)


# --------------------------------------------------------------------------------------
# written scenarios always read back identically
# --------------------------------------------------------------------------------------
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
TEXT = st.text(max_size=40)  # any code point but lone surrogates: newlines, quotes, NUL, ...


@st.composite
def scenario_dicts(draw):
    n = draw(st.integers(0, 3))
    s = draw(st.integers(1, 3))
    d = {}
    for table, shapes in SHAPES.items():
        d[table] = {}
        for k, shape in shapes.items():
            shp = tuple({"N": n, "S": s}.get(x, x) for x in shape)
            d[table][k] = draw(hnp.arrays(np.float64, shp, elements=ANY_FLOAT))
    return d


CONFIGS = st.builds(
    fj.SimConfig,
    duration=st.sampled_from([0.5, 1.0, 60.0, 123.4]),   # whole numbers of every control_period below
    dt=st.sampled_from([0.01]), control_period=st.sampled_from([0.01, 0.05, 0.1]),
    selection=st.sampled_from(["window", "strict"]), line0=st.sampled_from(["line", "segment"]),
    dtype=st.sampled_from(["float64", "float32"]), record_every=st.integers(0, 5),
    checkpoint=st.booleans(), smooth_sig=st.floats(0, 1e3), noise=st.booleans(),
    delay=st.integers(0, 4), progress=st.booleans())
META = st.fixed_dictionaries({}, optional={
    "name": TEXT, "description": TEXT,
    "marks": st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=4)})


def _identical(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        assert np.array_equal(x, y, equal_nan=True)
        fin = ~np.isnan(x)
        assert np.array_equal(np.signbit(x[fin]), np.signbit(y[fin]))  # -0.0 stays -0.0


@QUICK
@given(d=scenario_dicts(), cfg=CONFIGS, meta=META)
def test_written_scenarios_reload_identically(tmp_path_factory, d, cfg, meta):
    sc = scenario_from_dict(d)
    p = tmp_path_factory.mktemp("rt") / "s.toml"
    fj.dump(p, sc, cfg, meta)
    sc2, cfg2, meta2 = fj.load(p)
    _identical(sc, sc2)
    assert cfg2 == cfg and meta2 == meta
    assert fj.dumps(sc2, cfg2, meta2) == p.read_text(encoding="utf-8")  # a fixed point


# --------------------------------------------------------------------------------------
# hostile configs and files: ValueError, never another exception
# --------------------------------------------------------------------------------------
JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(-2**70, 2**70), ANY_FLOAT, st.text(max_size=6),
    st.sampled_from([0.01, 0.05, 1e-3, 1.0, 60.0, 0, 1, 2, "window", "float32", "segment", 1e-300, 1e300]),
    st.lists(st.integers(0, 3), max_size=2), st.dictionaries(st.text(max_size=2), st.integers(), max_size=1),
    st.just(np.float64(0.5)), st.just(np.int64(3)), st.just(np.bool_(True)), st.just(1j))
FIELDS = tuple(fj.SimConfig.__dataclass_fields__)


@settings(QUICK, max_examples=200)
@given(kw=st.dictionaries(st.sampled_from(FIELDS), JUNK, max_size=5))
def test_hostile_simconfig_is_a_valueerror(kw):
    try:
        cfg = fj.SimConfig(**kw)
    except ValueError as exc:
        assert str(exc).startswith("sim.") or "RK4 steps" in str(exc), exc
        return
    assert cfg.padded_instants * cfg.substeps <= MAX_STEPS
    assert all(type(getattr(cfg, k)) is type(getattr(fj.SimConfig(), k)) for k in FIELDS)
    assert hash(cfg) == hash(cfg.replace())


DOC = fj.dumps(BASE, BASE_CFG, fj.load("case2")[2])
LINES = DOC.split("\n")
LITERALS = ["true", "false", '"false"', '"1.5"', "[]", "[[]]", '[1, "a"]', "{a = 1}", "[{a = 1}]", "1e400",
            "-1e400", "nan", "-inf", "0", "-1", "1" + "0" * 30, "[1.0, 2.0, 3.0, 4.0, 5.0]", "[[1.0, 2.0]]",
            '"\\u00e9"', "1979-05-27", "07:32:00", "0x10", "[0.0, [1.0]]", "''", "1e-300", "1e300"]
TOML_VALUE = st.one_of(st.sampled_from(LITERALS), st.floats(allow_nan=False).map(repr),
                       st.integers(-2**63, 2**63 - 1).map(str))


@st.composite
def hostile_documents(draw):
    lines = list(LINES)
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(["value", "delete", "table", "array", "scalar_table", "unknown", "dup"]))
        ln = lines[i]
        m = re.match(r"^(\w+) = ", ln)
        h = re.match(r"^\[(\w+)\]$", ln)
        if kind == "value" and m:
            lines[i] = f"{m.group(1)} = {draw(TOML_VALUE)}"
        elif kind == "delete":
            del lines[i]
        elif kind == "array" and h:
            lines[i] = f"[[{h.group(1)}]]"
        elif kind == "scalar_table" and h:  # the whole table becomes `name = value`
            j = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("[")), len(lines))
            del lines[i:j]
            lines.insert(0, f"{h.group(1)} = {draw(TOML_VALUE)}")
        elif kind == "table" and m:
            lines[i] = f"[{m.group(1)}]"
        elif kind == "unknown":
            lines.insert(i, f"zz{draw(st.integers(0, 9))} = {draw(TOML_VALUE)}")
        elif kind == "dup" and m:
            lines.insert(i, ln)
    return "\n".join(lines)


@settings(QUICK, max_examples=200)
@given(text=hostile_documents())
def test_hostile_scenario_files_are_valueerrors(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("h") / "s.toml"
    p.write_text(text, encoding="utf-8")
    try:
        sc, cfg, meta = fj.load(p)
    except ValueError as exc:
        assert "\n" not in str(exc).split(": ", 1)[0]
        return
    # it loaded: then the document was well typed (nothing was coerced on the way)
    d = tomllib.loads(text)
    for k, v in d.get("sim", {}).items():
        if k == "implausible":        # a TOML list of field names, held as a sorted tuple (hashable)
            assert type(v) is list and cfg.implausible == tuple(sorted(set(v))), (k, v)
            continue
        assert type(v) is type(getattr(fj.SimConfig(), k)) or (type(v) is int and k in (
            "duration", "dt", "control_period", "smooth_sig", "select_tau")), (k, v)
        assert getattr(cfg, k) == v
    for table in SHAPES:
        for k, v in d.get(table, {}).items():
            flat = np.ravel(np.asarray(v, dtype=object)) if v != [] else []
            assert all(type(x) in (int, float) for x in flat), (table, k, v)
            np.testing.assert_array_equal(getattr(getattr(sc, table), k), np.asarray(v, np.float64).reshape(
                np.shape(getattr(getattr(sc, table), k))))
    assert set(meta) <= {"name", "description", "marks"}


@QUICK
@given(data=st.binary(max_size=200))
def test_random_bytes_are_valueerrors(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("b") / "s.toml"
    p.write_bytes(data)
    with pytest.raises(ValueError, match=re.escape(str(p))):
        fj.load(p)
