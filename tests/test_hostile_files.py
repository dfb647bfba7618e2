"""Issue 24, data loss and foreign folders: no command touches a file or folder it does not
own, temporary names never collide with a user's, an empty or unwritable --out is one
line, tampered sweep chunks are recomputed, a second run into a busy folder stops at once,
a garbage checkpoint is named, config trees are never a shared folder, and design inputs
and animate archives are checked field by field.

Cheap on purpose: every command is stopped before its first rollout (by the check under
test, or on the code before the fix by a stub that raises ``Ran``); one tiny sweep (Case I,
0.2 s, two scenarios) is the only compiled program.
"""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest

import ftibvs_jax as fj
from ftibvs_jax import cli
from ftibvs_jax.study import RUN_FILE, atomic_write, claim_folder


class Ran(Exception):
    """Raised by a stub in place of the work: the command got past its folder checks."""


def _boom(*a, **k):
    raise Ran()


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def _listing(d: Path) -> dict:
    return {str(p.relative_to(d)): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def _record(T: int = 6) -> dict:
    """A well-formed replay record (no simulation)."""
    return {"t": 0.1 * np.arange(T), "leader": np.tile([2.0, 0.0, 0.0], (T, 1)),
            "follower": np.zeros((T, 3)), "pixel": np.full((T, 2), 300.0), "beta": np.ones((T, 4)),
            "status": np.zeros(T, np.int32)}


# ---------------------------------------------------------------- temporary names
def test_animate_never_touches_a_file_beside_the_output(tmp_path, monkeypatch):
    from ftibvs_jax import animate as A
    from ftibvs_jax.replay_view import Movie
    sc, cfg, _ = fj.load("case1")
    mine = tmp_path / "o.partial.gif"
    mine.write_bytes(b"the user's own file")
    before = _listing(tmp_path)
    info = A.animate((sc, cfg, _record()), tmp_path / "o.gif", fps=10, max_frames=3, size=(160, 80))
    assert info["frames"] == 3 and mine.read_bytes() == b"the user's own file"
    assert _listing(tmp_path).keys() == before.keys() | {"o.gif"}         # no temporary file left
    # a replay failing half-way: the output is not written, the user's file is kept, nothing is left
    render = Movie.render
    monkeypatch.setattr(Movie, "render", lambda self, j: render(self, j) if j == 0 else _boom())
    with pytest.raises(Ran):
        A.animate((sc, cfg, _record()), tmp_path / "p.gif", fps=10, max_frames=3, size=(160, 80))
    assert _listing(tmp_path).keys() == before.keys() | {"o.gif"} and mine.read_bytes() == b"the user's own file"


def test_failed_writes_leave_nothing(tmp_path, monkeypatch, capsys):
    # design --out a folder: refused before any work, nothing written beside it
    (tmp_path / "dir").mkdir()
    before = _listing(tmp_path)
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--out", str(tmp_path / "dir")]) == 2
    assert "is a folder" in _one_line(capsys.readouterr().err) and _listing(tmp_path) == before
    # fj.dump (scenario files of every command) leaves a user's <out>.tmp alone
    (tmp_path / "s.toml.tmp").write_text("mine")
    fj.dump(tmp_path / "s.toml", *fj.load("case1"))
    assert (tmp_path / "s.toml.tmp").read_text() == "mine" and fj.load(tmp_path / "s.toml")[0] is not None
    (tmp_path / "s.toml.tmp").unlink()
    (tmp_path / "s.toml").unlink()
    # an atomic write that fails at the rename leaves the old file and no temporary one
    (tmp_path / "x.toml").write_text("old")
    monkeypatch.setattr(os, "replace", lambda *a: _boom())
    with pytest.raises(Ran):
        atomic_write(tmp_path / "x.toml", "new")
    assert (tmp_path / "x.toml").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir", "x.toml"]


# ---------------------------------------------------------------- folders a command owns
def _folder(tmp_path, what):
    d = tmp_path / what
    if what == "user":                          # a user's folder with their own compare.md
        d.mkdir()
        (d / "compare.md").write_text("my notes")
    elif what != "new":
        claim_folder(d, what, "h" if what == "sweep" else None, {"name": what})
    return d


@pytest.mark.parametrize("cmd, what, refused", [
    ("compare", "user", True), ("compare", "sweep", True), ("compare", "simulate", True),
    ("reproduce", "user", True), ("reproduce", "sweep", True), ("reproduce", "compare", True),
    ("compare", "compare", False), ("reproduce", "reproduce", False), ("compare", "new", False),
])
def test_compare_and_reproduce_write_only_their_own_folders(tmp_path, monkeypatch, capsys, cmd, what, refused):
    from ftibvs_jax import compare
    monkeypatch.setattr(compare, "run", _boom)
    monkeypatch.setattr(fj, "simulate", _boom)
    d = _folder(tmp_path, what)
    before = _listing(d) if d.exists() else None
    if not refused:                             # its own folder (or a new one): rewritten
        with pytest.raises(Ran):
            cli.main([cmd, "--out", str(d)])
        assert json.loads((d / RUN_FILE).read_text())["kind"] == cmd
        return
    assert cli.main([cmd, "--out", str(d)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "choose another --out" in err and _listing(d) == before


def test_sweep_controllers_refuse_a_simulate_folder(tmp_path, monkeypatch, capsys):
    import sweeps.runner
    from sweeps.cli import main
    monkeypatch.setattr(sweeps.runner, "run_sweep", _boom)
    d = _folder(tmp_path, "simulate")
    before = _listing(d)
    assert main(["case1_calibration", "--out", str(d), "--controllers", "ftibvsc,ibvs"]) == 2
    assert "holds a 'simulate' run" in _one_line(capsys.readouterr().err) and _listing(d) == before
    with pytest.raises(Ran):                    # a new folder is its own
        main(["case1_calibration", "--out", str(tmp_path / "c"), "--controllers", "ftibvsc,ibvs"])
    assert json.loads((tmp_path / "c" / RUN_FILE).read_text())["kind"] == "sweep-controllers"


# ---------------------------------------------------------------- --out '' and read-only --out
def _main(prog):
    if prog == "ftibvs":
        return cli.main
    return __import__({"ftibvs-sweep": "sweeps", "ftibvs-tune": "tuning", "ftibvs-falsify": "falsify"}[prog]
                      + ".cli", fromlist=["main"]).main


@pytest.mark.parametrize("prog, args", [
    ("ftibvs", ["simulate", "case1"]), ("ftibvs", ["reproduce"]), ("ftibvs", ["compare"]),
    ("ftibvs", ["animate", "case1"]), ("ftibvs", ["design", "--from", "case1", "--n-min", "175"]),
    ("ftibvs-sweep", ["case1_calibration"]), ("ftibvs-tune", ["case1_tracking"]), ("ftibvs-falsify", ["case2"]),
])
def test_empty_out_is_refused(tmp_path, monkeypatch, capsys, prog, args):
    import sweeps.runner
    from ftibvs_jax import compare
    for mod, name in ((fj, "simulate"), (compare, "run"), (sweeps.runner, "run_sweep")):
        monkeypatch.setattr(mod, name, _boom)   # the code before the fix ran them
    monkeypatch.chdir(tmp_path)                 # ... writing into the working directory
    (tmp_path / "mine.txt").write_text("x")
    assert _main(prog)([*args, "--out", ""]) == 2
    assert "--out: an empty path is not an output path" in _one_line(capsys.readouterr().err)
    assert sorted(os.listdir(tmp_path)) == ["mine.txt"]


@pytest.mark.parametrize("prog, args", [
    ("ftibvs-sweep", ["case1_calibration"]), ("ftibvs-tune", ["case1_tracking"]), ("ftibvs-falsify", ["case2"]),
])
def test_read_only_out_is_one_line(tmp_path, capsys, prog, args):
    ro = tmp_path / "ro"
    ro.mkdir()
    # root ignores permission bits; /sys refuses a new folder even to root
    out = Path("/sys/ftibvs_read_only/run") if os.geteuid() == 0 else ro / "run"
    ro.chmod(0o500)
    try:
        rc = _main(prog)([*args, "--out", str(out)])
    finally:
        ro.chmod(0o700)
    assert rc == 2 and "cannot write there" in _one_line(capsys.readouterr().err)


def test_write_error_during_a_study_is_one_line(tmp_path, monkeypatch, capsys):
    import sweeps.runner
    from sweeps.cli import main

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "s" / "chunks"))
    monkeypatch.setattr(sweeps.runner, "run_sweep", denied)
    assert main(["case1_calibration", "--out", str(tmp_path / "s")]) == 2
    assert "Permission denied" in _one_line(capsys.readouterr().err)


# ---------------------------------------------------------------- sweep chunks: checksum, lock
TINY = {"name": "tiny24", "base": "case1", "seed": 5, "n": 2, "chunk_size": 2,
        "sim": {"duration": 0.2, "dtype": "float64"},
        "vary": {"robots.h": {"dist": "uniform", "low": 0.2, "high": 0.4}}}


@pytest.mark.parametrize("damage", ["altered", "mins removed"])
def test_tampered_chunk_is_recomputed(tmp_path, capsys, damage):
    from sweeps import run_sweep
    out = tmp_path / "s"
    run = lambda: run_sweep(TINY, out, progress=False, plots=False, quiet=False)
    first = run()
    part = out / "chunks" / "g000_c000000.p0of1.npz"
    z = dict(np.load(part))
    if damage == "altered":                     # still a valid chunk: other margins
        z["mins"] = z["mins"] + 1.0
    else:                                       # index, hash and status intact
        del z["mins"]
    np.savez(part, **z)
    capsys.readouterr()
    again = run()
    err = capsys.readouterr().err
    assert "g000_c000000.p0of1.npz is damaged" in err and "SHA-256" in err and "recomputing" in err
    for k in first:
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)


@pytest.mark.parametrize("damage", [None, "mins removed"])
def test_folder_without_a_chunk_index_keeps_its_whole_chunks(tmp_path, capsys, damage):
    # a sweep folder written before the SHA-256 index: complete parts are trusted (no work
    # lost), a part with an array missing is recomputed
    from sweeps import run_sweep
    out = tmp_path / "s"
    run = lambda: run_sweep(TINY, out, progress=False, plots=False, quiet=False)
    first = run()
    for f in (out / "chunks").glob("sha256.*"):
        f.unlink()
    part = out / "chunks" / "g000_c000000.p0of1.npz"
    if damage:
        z = dict(np.load(part))
        del z["mins"]
        np.savez(part, **z)
    capsys.readouterr()
    again = run()
    err = capsys.readouterr().err
    assert ("is damaged" in err) == bool(damage)
    for k in first:
        np.testing.assert_array_equal(again[k], first[k], err_msg=k)


def test_second_run_into_a_busy_folder_stops_at_once(tmp_path, monkeypatch, capsys):
    import sweeps.runner
    from sweeps.cli import main
    from ftibvs_jax.study.files import LOCK_FILE, folder_lock
    monkeypatch.setattr(sweeps.runner, "run_sweep", _boom)
    out = tmp_path / "s"
    out.mkdir()
    (out / LOCK_FILE).write_text(f"{os.getppid()} {socket.gethostname()}\n")   # a live run of another process
    assert main(["case1_calibration", "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert f"another run is writing this folder (process {os.getppid()}" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]            # nothing computed, nothing written
    # a lock whose process is gone is stale: taken over, and removed at the end
    dead = subprocess.Popen(["true"])
    dead.wait()
    (out / LOCK_FILE).write_text(f"{dead.pid} {socket.gethostname()}\n")
    with folder_lock(out):
        assert (out / LOCK_FILE).read_text().split()[0] == str(os.getpid())
    assert not (out / LOCK_FILE).exists()


# ---------------------------------------------------------------- tuning checkpoint
@pytest.mark.parametrize("content", [b"\x80\x04garbage bytes", b"PK\x03\x04 not a zip", "pickle"])
def test_garbage_checkpoint_is_named(tmp_path, content):
    from tuning.cli import _resume_note
    from tuning.train import CKPT_FILE, CKPT_KEYS, load_checkpoint
    ck = tmp_path / CKPT_FILE
    if content == "pickle":
        np.savez(ck, iteration=np.asarray([{"a": 1}], dtype=object))
    else:
        ck.write_bytes(content)
    for call in (lambda: load_checkpoint(ck, CKPT_KEYS), lambda: _resume_note(tmp_path, None, 3)):
        with pytest.raises(ValueError) as exc:
            call()
        msg = str(exc.value)
        assert str(ck) in msg and "not a checkpoint of ftibvs-tune" in msg and "allow_pickle" not in msg
    np.savez(ck, iteration=2)                   # a valid archive without the arrays a resumed run reads
    with pytest.raises(ValueError, match=r"not a checkpoint of ftibvs-tune \(lacks \['theta'"):
        load_checkpoint(ck, CKPT_KEYS)


# ---------------------------------------------------------------- base paths in config files
@pytest.mark.parametrize("value, source", [
    ("../etc/x.toml", "/tmp/spec.toml"),          # a config directly in /tmp: not the whole of /
    ("sub/x.toml", "/tmp/spec.toml"),             # ... nor the whole of /tmp
    ("../other/x.toml", "/tmp/mine/spec.toml"),   # a config in /tmp/mine: not the rest of /tmp
    ("etc/x.toml", "/spec.toml"),
])
def test_config_tree_is_never_a_shared_folder(value, source):
    from ftibvs_jax.study import resolve_path
    with pytest.raises(ValueError, match=r"the path leaves .*never in a shared folder"):
        resolve_path(value, source)
    ok = "ftibvs_absent_24.toml"                                     # beside the config: fine
    assert resolve_path(ok, "/tmp/spec.toml") == f"/tmp/{ok}"


def test_base_naming_another_kind_of_file_shows_none_of_it(tmp_path):
    from sweeps import load_spec
    from ftibvs_jax.params import TABLES
    from ftibvs_jax.scenarios import META_KEYS
    from ftibvs_jax.study.config import SCENARIO_KEYS
    assert set(SCENARIO_KEYS) == set(META_KEYS) | {"sim"} | set(TABLES)
    (tmp_path / "specs").mkdir()
    (tmp_path / "secret.toml").write_text('[database_credentials]\nuser = "admin"\n')
    spec = tmp_path / "specs" / "s.toml"
    spec.write_text('name = "s"\nbase = "../secret.toml"\nn = 2\n[vary]\n'
                    '"robots.h" = {dist = "uniform", low = 0.2, high = 0.4}\n')
    with pytest.raises(ValueError) as exc:
        load_spec(spec)
    assert "not a scenario file" in str(exc.value) and "database" not in str(exc.value)
    assert "admin" not in str(exc.value)


# ---------------------------------------------------------------- design --from / --base
DESIGN = ["--width", "640", "--height", "480", "--focal", "376", "--r-l", "0.8", "--r-f", "0.8", "--h", "0.3",
          "--desired", "480", "200", "--beta-inf", "15", "3", "--epsilon", "2"]


BAD_TABLES = [
    ("camera = [1, 2]\n", r"\[camera\] must be a table, got list"),
    ("[[robots]]\nr_l = 1\n", r"\[robots\] must be a table, got list"),
    ("boundary = 5\n", r"\[boundary\] must be a table, got int"),
    ('[robots]\nleader0 = "x"\nfollower0 = [0, 0, 0]\n', r"robots.leader0 must be a list of finite numbers of "
                                                     r"shape \[3\]"),
    ("[obstacles]\nradii = [1.0]\ncenters = 5\n", r"obstacles.centers must be a list .* shape \[1, 2\]"),
    ("[obstacles]\nradii = [1.0]\ncenters = [[1.0, 1" + "0" * 400 + "]]\n",
     r"obstacles.centers must be a list .* shape \[1, 2\]"),             # an integer beyond float64
    ("sim = 5\n", r"\[sim\] must be a table, got int"),
    ('leader = "fast"\n', r"\[leader\] must be a table, got str"),
]


@pytest.mark.parametrize("text, flags, match", [(t, DESIGN, m) for t, m in BAD_TABLES] + [
    ('[camera]\nm0 = "320"\nn0 = 240\n', [], r"camera.m0 must be a finite number, got '320'"),
    ("[boundary]\nepsilon = true\n", [], r"boundary.epsilon must be a finite number, got True"),
])
def test_design_from_is_checked_field_by_field(tmp_path, capsys, text, flags, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    assert cli.main(["design", "--from", str(f), *flags]) == 2
    err = _one_line(capsys.readouterr().err)
    assert re.search(f"--from {re.escape(str(f))}: " + match, err), err


@pytest.mark.parametrize("text, match", [BAD_TABLES[i] for i in (0, 1, 3, 4)] + [
    ("[robots]\nr_l = 0.8\n", r"missing scenario table"),
])
def test_design_base_is_checked_field_by_field(tmp_path, capsys, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    assert cli.main(["design", "--from", "case1", "--n-min", "175", "--base", str(f), "--out",
                     str(tmp_path / "o.toml")]) == 2
    err = _one_line(capsys.readouterr().err)
    assert re.search(f"--base {re.escape(str(f))}: .*" + match, err), err
    assert not (tmp_path / "o.toml").exists()


# ---------------------------------------------------------------- animate archives
@pytest.mark.parametrize("key, value, match", [
    ("follower", lambda r: r["follower"][:, :2], r"'follower' must be numeric of shape \[T, 3\]"),
    ("pixel", lambda r: r["pixel"][:, 0], r"'pixel' must be numeric of shape \[T, 2\]"),
    ("beta", lambda r: r["beta"][:, :3], r"'beta' must be numeric of shape \[T, 4\]"),
    ("beta", lambda r: np.array(["x"] * 6), r"'beta' must be numeric"),
    ("t", lambda r: np.stack([r["t"]] * 2, 1), r"'t' must be numeric of shape \[T\]"),
    ("t", lambda r: r["t"][::-1].copy(), r"'t' must not decrease"),
    ("status", lambda r: r["status"][:3], r"'status' must be integer of shape \[T\]"),
    ("status", lambda r: r["status"] + 0.5, r"'status' must be integer"),
    ("status", lambda r: np.where(np.arange(6) > 2, 99, 0), r"unknown status code 99 \(row 3\); the codes are 0..8"),
    ("status", lambda r: np.where(np.arange(6) > 2, -1, 0), r"unknown status code -1"),
    ("sel", lambda r: np.full((6, 7), 5), r"'sel' must be integer of shape \[T, 2\]"),
])
def test_animate_archive_shapes_and_codes(tmp_path, capsys, key, value, match):
    from ftibvs_jax import replay
    sc, cfg, meta = fj.load("case1")
    rec = _record()
    rec[key] = value(rec)
    with pytest.raises(ValueError, match=match):
        replay.load_run((sc, cfg, rec))
    if key == "status":                          # the same from an archive, through the command
        d = tmp_path / "run"
        d.mkdir()
        np.savez(d / "trajectory.npz", **rec)
        fj.dump(d / "scenario.toml", sc, cfg, meta)
        assert cli.main(["animate", str(d), "--out", str(tmp_path / "a.gif")]) == 2
        assert str(d / "trajectory.npz") in _one_line(capsys.readouterr().err)
        assert not (tmp_path / "a.gif").exists()


def test_coordinator_wait_is_bounded(monkeypatch, tmp_path, capsys):
    import jax
    from sweeps.cli import main
    seen = {}

    def fake(**kw):
        seen.update(kw)
        raise SystemExit(7)         # stop before any work
    monkeypatch.setattr(jax.distributed, "initialize", fake)
    args = ["case1_calibration", "--out", str(tmp_path / "o"), "--coordinator", "127.0.0.1:1",
            "--num-processes", "2", "--process-id", "0"]
    with pytest.raises(SystemExit):
        main(args + ["--coordinator-timeout", "5"])
    assert seen["initialization_timeout"] == 5
    assert "waiting up to 5 s for 2 processes" in capsys.readouterr().err
    assert main(args + ["--coordinator-timeout", "0"]) == 2
    assert "--coordinator-timeout must be in [1, 86400] s" in capsys.readouterr().err


def test_design_base_says_it_copies_the_camera_into_camera_model(tmp_path, capsys):
    from ftibvs_jax import cli
    import tomllib
    from ftibvs_jax.scenarios import scenario_path
    out, base = tmp_path / "d.toml", tmp_path / "base.toml"
    text = scenario_path("case2").read_text()
    cam = tomllib.loads(text)["camera"]
    base.write_text(text + "\n[camera_model]\n" + "".join(f"{k} = {v!r}\n" for k, v in cam.items()))
    # a base with a [camera_model] table: the designed camera goes into both, and is said so
    assert cli.main(["design", "--from", "case2", "--base", str(base), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "[camera_model] (the camera the controller assumes) is written equal to the designed [camera]" in said
