"""Animated replays (ftibvs_jax.animate): frame plan, GIF frame count/size/delays, the
event frame's drawn text (read from the figure's Text artists), sources, errors."""
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

jax.config.update("jax_enable_x64", True)

import ftibvs_jax as fj  # noqa: E402
from ftibvs_jax import animate as A  # noqa: E402

SMALL = (480, 200)   # px: small frames keep the tests fast


@pytest.fixture(scope="module")
def runs():
    """Case II over 12 s (one compile): the shipped gains (ok) and k1 = k2 ~ 0, which drives the
    follower into obstacle 0 at t = 9.78 s."""
    sc, cfg, _ = fj.load("case2")
    cfg = cfg.replace(duration=12.0)
    ok = fj.simulate(sc, cfg)
    sc_ev = sc.replace(gains=sc.gains.replace(k1=1e-9, k2=1e-9))
    ev = fj.simulate(sc_ev, cfg)
    assert ok.status_name == "ok" and ev.status_name == "collision_obstacle"
    return {"ok": (sc, cfg, ok.record), "event": (sc_ev, cfg, ev.record)}


def test_frame_plan_by_hand():
    t = np.arange(1000) * 0.01                       # 0 .. 9.99 s
    rows, evf, clock = A.frame_plan([t], [np.zeros(1000, int)], fps=10, speed=1.0)
    # one frame every 0.1 s (rows 0, 10, ..., 990) plus the last row 999 (t = 9.99 s)
    assert rows[:, 0].tolist() == list(range(0, 1000, 10)) + [999] and evf == [None]
    np.testing.assert_allclose(clock[:3], [0.0, 0.1, 0.2])
    st = np.zeros(1000, int)
    st[505:] = 5                                     # event at row 505, t = 5.05 s
    rows, evf, _ = A.frame_plan([t], [st], fps=10, speed=2.0)
    # every 0.2 s up to 5.0 s (26 frames), the event row, then held 1 s (9 more frames)
    assert rows[:26, 0].tolist() == list(range(0, 501, 20))
    assert evf == [26] and rows[26:, 0].tolist() == [505] * 10 and len(rows) == 36
    rows, evf, _ = A.frame_plan([t], [st], fps=10, speed=2.0, max_frames=12)
    assert len(rows) == 12 and rows[0, 0] == 0 and evf[0] is not None and rows[evf[0], 0] == 505
    assert A.frame_plan([t], [st], fps=10, max_frames=1)[0][:, 0].tolist() == [505]
    with pytest.raises(ValueError, match="fps"):
        A.frame_plan([t], [st], fps=0)


def test_gif_frame_count_size_and_delay(runs, tmp_path):
    out = tmp_path / "ok.gif"
    info = A.animate(runs["ok"], out, fps=5, speed=1.0, size=SMALL)
    # 12 s at dt 0.01: frames at 0, 0.2, ..., 11.8 s (60) and the last instant 11.99 s
    assert info["frames"] == 61 and info["event_frame"] is None and info["path"] == str(out)
    with Image.open(out) as im:
        assert im.n_frames == 61 and im.size == SMALL
        assert im.info["duration"] == 200          # ms, 1 / fps
        assert im.info.get("loop") == 0
    info = A.animate(runs["ok"], out, fps=10, speed=3.0, max_frames=17, size=(320, 160))
    with Image.open(out) as im:
        assert info["frames"] == im.n_frames == 17 and im.size == (320, 160)
    assert not list(tmp_path.glob("*.partial*"))


def test_event_frame_is_held_and_labelled(runs, tmp_path):
    out = tmp_path / "event.gif"
    info = A.animate(runs["event"], out, fps=10, speed=2.0, size=SMALL)
    # frames every 0.2 s up to 9.6 s (49), the event instant 9.78 s, held 1 s (9 repeats)
    assert info["event_frame"] == 49 and info["frames"] == 59
    assert info["event"] == "collision_obstacle" and info["event_time"] == pytest.approx(9.78)
    texts = A.frame_texts(runs["event"], frame=info["event_frame"], fps=10, speed=2.0, size=SMALL)
    assert "status: collision_obstacle" in texts
    label = [s for s in texts if s.startswith("collision_obstacle at t = 9.78 s")]
    assert label and "obstacle" in label[0]
    assert any(s.startswith("t = 9.78 s") for s in texts)
    assert A.frame_texts(runs["event"], frame="event", fps=10, speed=2.0, size=SMALL) == texts
    before = A.frame_texts(runs["event"], frame=48, fps=10, speed=2.0, size=SMALL)
    assert "status: ok" in before and not any("collision" in s for s in before)
    with Image.open(out) as im:
        assert im.n_frames == 59
        im.seek(49)
        ev_px = np.asarray(im.convert("RGB"))
        im.seek(58)
        assert np.array_equal(np.asarray(im.convert("RGB")), ev_px)    # held


def test_gif_decodes_to_the_drawn_frames(runs, tmp_path):
    """The streamed GIF (delta rectangles, transparent unchanged pixels, per-frame colour
    tables) decodes to the blitted canvas up to palette rounding."""
    out = tmp_path / "x.gif"
    A.animate(runs["event"], out, fps=10, speed=4.0, size=SMALL)
    movie = A._Movie([A.load_run(runs["event"])], 10, 4.0, None, SMALL)
    with Image.open(out) as im:
        for j in (0, 1, 12, movie.n_frames - 1):
            movie.render(j)
            ref = np.asarray(movie.fig.canvas.buffer_rgba())[..., :3].astype(int)
            im.seek(j)
            got = np.asarray(im.convert("RGB")).astype(int)
            assert np.abs(ref - got).mean() < 1.0


def test_mp4_without_ffmpeg_names_the_tool(runs, tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    with pytest.raises(RuntimeError, match=r"ffmpeg.*\.gif"):
        A.animate(runs["ok"], tmp_path / "x.mp4")
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        A.animate(runs["ok"], tmp_path / "x.avi")


def test_npz_source_with_scenario_toml(runs, tmp_path):
    sc, cfg, rec = runs["event"]
    d = tmp_path / "run"
    d.mkdir()
    np.savez(d / "trajectory.npz", **rec)
    with pytest.raises(ValueError, match="scenario.toml"):
        A.animate(d / "trajectory.npz", tmp_path / "a.gif")
    fj.dump(d / "scenario.toml", sc, cfg, {"name": "case2_k0"})
    info = A.animate(d / "trajectory.npz", tmp_path / "a.gif", fps=10, speed=4.0, max_frames=8, size=SMALL)
    assert info["frames"] == 8 and info["event"] == "collision_obstacle"
    texts = A.frame_texts(d, frame="event", fps=10, speed=4.0, max_frames=8, size=SMALL)   # the folder works too
    assert "case2_k0" in texts and "status: collision_obstacle" in texts


def test_hand_built_record_without_optional_keys():
    sc, cfg, _ = fj.load("case2")
    T = 40
    t = np.arange(T) * 0.1
    leader = np.stack([t, np.zeros(T), np.zeros(T)], 1)
    follower = leader - np.array([3.0, 0.0, 0.0])
    pixel = np.tile([480.0, 200.0], (T, 1))
    pixel[30:] = [np.inf, np.nan]                    # a non-finite pixel at the event is drawn without error
    rec = {"t": t, "leader": leader, "follower": follower, "pixel": pixel,
           "beta": np.tile([-20.0, 20.0, -5.0, 5.0], (T, 1)), "status": np.r_[np.zeros(30, int), np.full(10, 2)]}
    texts = A.frame_texts((sc, None, rec), frame=-1, fps=10, size=SMALL)
    assert "status: fov" in texts and any(s.startswith("fov at t = 3.00 s") for s in texts)
    assert "status: ok" in A.frame_texts((sc, None, rec), frame=29, fps=10, size=SMALL)
    with pytest.raises(ValueError, match="pixel"):
        A.frame_texts((sc, None, {k: v for k, v in rec.items() if k != "pixel"}), frame=0)


def test_grid_of_runs(runs, tmp_path):
    out = tmp_path / "grid.gif"
    info = A.animate_grid([runs["ok"], runs["event"]], out, fps=5, speed=4.0, ncols=2, max_frames=10)
    assert info["frames"] == 10 and info["events"] == [None, "collision_obstacle"]
    assert info["event_frames"][0] is None and info["event_frames"][1] is not None
    with Image.open(out) as im:
        assert im.n_frames == 10 and im.size == (2 * A.DEFAULT_CELL[0], A.DEFAULT_CELL[1] + 30)
    texts = A.frame_texts([runs["ok"], runs["event"]], frame=-1, fps=5, speed=4.0, max_frames=10,
                          grid=True, ncols=2)
    assert "#0 run: ok" in texts and "#1 run: collision_obstacle at t = 9.78 s" in texts


def test_import_does_not_load_matplotlib():
    code = ("import sys, ftibvs_jax, ftibvs_jax.animate; "
            "assert not any(m.startswith('matplotlib') for m in sys.modules), 'matplotlib imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(Path(fj.__file__).parents[1]))


def test_world_legend_names_obstacles_and_safe_circles(runs):
    texts = A.frame_texts(runs["ok"], frame=0, fps=10, size=SMALL)
    assert "obstacle O_j" in texts and "safe circles r_l, r_f" in texts
