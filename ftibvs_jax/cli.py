"""`ftibvs`: simulate a scenario, reproduce the paper, animate a run."""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from ftibvs_jax.study.files import check_out_dir, check_out_file  # noqa: F401 (the --out checks, shared)


def _setup(dtype: str = "float64"):
    import jax
    jax.config.update("jax_enable_x64", True)


def _load(src: str, args):
    """Load a scenario and apply the command-line overrides. ``--dt`` alone keeps the
    scenario's control period (it must then be a whole multiple of the new dt); give
    ``--control-period`` to change T_c. ``--gains FILE`` replaces the gains it names
    (``fj.with_gains``). Nothing is changed silently."""
    import ftibvs_jax as fj
    sc, cfg, meta = fj.load(src)
    gains = getattr(args, "gains", None)
    if isinstance(gains, str):
        sc = fj.with_gains(sc, gains)
    over = {}
    for k, a in (("duration", "duration"), ("dt", "dt"), ("control_period", "control_period"), ("dtype", "dtype")):
        v = getattr(args, a, None)
        if v is not None:
            over[k] = v
    try:
        return sc, cfg.replace(**over), meta
    except ValueError as exc:
        flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in over.items())
        hint = ""
        if "dt" in over and "control_period" not in over:
            hint = (f"; the scenario's control period is {cfg.control_period} s and --dt does not change it: "
                    f"give --control-period too (a whole multiple of --dt)")
        raise ValueError(f"{src} with {flags}: {exc}{hint}") from None


def run_one(sc, cfg, meta, out_dir, figures=True, controller=None, quiet=False, seed=None, extra=None):
    """Simulate one scenario and write trajectory, summary, scenario file and figures.
    ``seed``: the noise seed (an int, ``fj.simulate``'s key; None: the default key)."""
    import ftibvs_jax as fj
    from ftibvs_jax import io
    long_run = cfg.n_control * cfg.substeps > 20000
    t0 = time.perf_counter()
    res = fj.simulate(sc, cfg.replace(progress=long_run and not quiet, record_every=max(cfg.record_every, 1)),
                      controller or fj.FTIBVSC(), key=seed)
    wall = time.perf_counter() - t0
    s = io.write_run(out_dir, res, sc, cfg, meta, wall, seed=seed, extra=extra)
    if figures:
        from ftibvs_jax import plotting
        plotting.save_all(res.record, sc, out_dir, marks=(meta or {}).get("marks", ()), title=(meta or {}).get("name", ""))
    return res, s


def _line(name, s):
    mm = s["min_margins"]
    f = lambda x: "inf" if x is None else f"{x:.3f}"
    ev = "-" if s["event"] is None else f"{s['event']['cause']} at {s['event']['time']:.2f} s"
    return (f"| {name} | {s['status']} | {ev} | {f(mm['leader'])} | {f(mm['obstacle'])} | {f(mm['occlusion'])} | "
            f"{f(mm['boundary'])} | {s['final_error'][0]:.3f}, {s['final_error'][1]:.3f} |")


HEADER = ("| run | status | first event | min leader clearance (m) | min obstacle clearance (m) | "
          "min occlusion margin (m) | min boundary margin (px) | final (e_m, e_n) (px) |\n|---|---|---|---|---|---|---|---|")


def cmd_simulate(args):
    _setup()
    sc, cfg, meta = _load(args.scenario, args)
    if args.seed is not None and not cfg.noise:
        print(f"ftibvs simulate: note: --seed {args.seed} has no effect: {args.scenario} has [sim] noise = false",
              file=sys.stderr)
    from ftibvs_jax import api
    if args.assumption1 == "refuse":     # before the folder is claimed
        api.check_assumption1(sc, cfg, "refuse")
    check_out_dir(args.out)
    from ftibvs_jax.study import claim_folder
    extra = {"gains_file": None if args.gains is None else str(Path(args.gains).resolve())}
    claim_folder(args.out, "simulate", None, {"name": meta.get("name", args.scenario), "seed": args.seed,
                                              "source": args.scenario, **extra})  # refuses another command's folder
    with api.assumption1_mode(args.assumption1):
        res, s = run_one(sc, cfg, meta, args.out, figures=not args.no_figures, seed=args.seed, extra=extra)
    print(HEADER)
    print(_line(meta.get("name", args.scenario), s))
    print(f"wrote {args.out}/trajectory.npz, summary.json, scenario.toml" + ("" if args.no_figures else " and figures"))
    return 0


def reproduce(out: str, dtype=None, figures=True) -> dict:
    """Run Case I, Case II, the experiment and Case II with k1 = k2 = 0; write every figure."""
    import numpy as np

    import ftibvs_jax as fj
    from ftibvs_jax import io, plotting
    out = Path(out)
    results, lines = {}, []
    from ftibvs_jax.study import atomic_write, claim_folder
    claim_folder(out, "reproduce", None, {"name": "reproduce", "dtype": dtype})  # refuses a folder it did not write
    runs = [("case1", None), ("case2", None), ("experiment", None), ("case2_k1k2_0", "case2")]
    for name, base in runs:
        print(f"{name} ...", file=sys.stderr, flush=True)
        sc, cfg, meta = fj.load(base or name)
        if dtype:
            cfg = cfg.replace(dtype=dtype)
        meta = dict(meta, name=name)
        validate = True
        if name == "case2_k1k2_0":
            sc = sc.replace(gains=sc.gains.replace(k1=np.asarray(0.0), k2=np.asarray(0.0)))
            meta["description"] = "Case II with the obstacle terms off (k1 = k2 = 0): must collide"
            validate = False
        t0 = time.perf_counter()
        res = fj.simulate(sc, cfg.replace(progress=True), validate=validate)
        s = io.write_run(out / name, res, sc, cfg, meta, time.perf_counter() - t0)
        if figures:
            plotting.save_all(res.record, sc, out / name, marks=meta.get("marks", ()), title=name)
        results[name] = (sc, res, s)
        lines.append(_line(name, s))
    if figures:  # Fig. 7a-style comparison: the obstacle-blind follower collides
        sc2, r2, _ = results["case2"]
        _, rb, _ = results["case2_k1k2_0"]
        ax = plotting.phase_plane(r2.record, sc2, marks=(0, 10, 45, 80))
        k = int(np.nonzero(rb.record["status"])[0][0]) if np.any(rb.record["status"]) else None
        rec_b = {kk: v[: (k + 1) if k is not None else None] for kk, v in rb.record.items()}
        plotting.phase_plane(rec_b, sc2, ax=ax, label="k1 = k2 = 0", color="tab:green", show_leader=False)
        if k is not None:
            ax.plot(*rb.record["follower"][k, :2], "kx", ms=9, label="collision")
        ax.legend(fontsize=8)
        plotting.save_figure(ax.figure, out / "case2_comparison.png")
    table = HEADER + "\n" + "\n".join(lines) + "\n"
    atomic_write(out / "reproduce.md", table)
    print(table)
    return results


def cmd_reproduce(args):
    _setup()
    check_out_dir(args.out)
    reproduce(args.out, dtype=args.dtype, figures=not args.no_figures)
    print(f"wrote {args.out}/<run>/... and {args.out}/reproduce.md")
    return 0


def cmd_animate(args):
    _setup()
    check_out_file(args.out)
    from ftibvs_jax import animate
    with tempfile.TemporaryDirectory() as tmp:
        source = args.source
        if args.gains is not None:      # a scenario with a gain set: simulated from a scenario file
            import ftibvs_jax as fj
            p = Path(source)
            if p.is_dir() or p.suffix == ".npz":
                raise ValueError(f"--gains applies to a scenario (a name or .toml file), not to the recorded run "
                                 f"{source}: give its scenario.toml to simulate it again with the gains")
            sc, cfg, meta = fj.load(source)
            source = Path(tmp) / f"{Path(str(args.source)).stem}.toml"
            fj.dump(source, fj.with_gains(sc, args.gains), cfg, meta)
        info = animate.animate(source, args.out, fps=args.fps, speed=args.speed, max_frames=args.max_frames,
                               progress=True)
    print(f"wrote {info['path']} ({info['frames']} frames)")
    return 0


def cmd_compare(args):
    _setup()
    check_out_dir(args.out)
    from ftibvs_jax import api, compare
    with api.assumption1_mode(args.assumption1):
        return compare.main(args)


A1_HELP = ("what to do when the leader's path breaks Assumption 1 (passes within r_l of an obstacle, or between "
           "two obstacles closer than 2 r_f): refuse (default; one error line naming the obstacle and the clearance) "
           "or flag (simulate anyway, with a warning)")
GAINS_HELP = ("a gain set: tuned.json of ftibvs-tune (or its folder), a JSON {name: value} object "
              "(names K1, K1[0], ..., k2) or a scenario / [gains] TOML file")


def main(argv=None) -> int:
    from ftibvs_jax.study import add_version, run_main
    from ftibvs_jax.plotting import add_figure_args, use_figure_args  # --format, --dpi (no matplotlib import)
    p = argparse.ArgumentParser(prog="ftibvs", description=__doc__)
    add_version(p)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("simulate", help="simulate one scenario (a shipped name or a TOML file)")
    s.add_argument("scenario", help="case1 | case2 | experiment | path/to/scenario.toml")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--duration", type=float, help="simulated time (s)")
    s.add_argument("--dt", type=float, help="RK4 step (s)")
    s.add_argument("--control-period", dest="control_period", type=float, help="controller period T_c (s), a multiple of dt")
    s.add_argument("--dtype", choices=("float32", "float64"))
    s.add_argument("--gains", metavar="FILE", help="replace the scenario's gains by " + GAINS_HELP)
    s.add_argument("--seed", type=int, help="seed of the sensor noise (scenarios with [sim] noise = true); "
                                            "default: the fixed default key")
    s.add_argument("--no-figures", action="store_true")
    s.add_argument("--assumption1", choices=("refuse", "flag"), default="refuse", help=A1_HELP)
    add_figure_args(s)
    s.set_defaults(fn=cmd_simulate)
    r = sub.add_parser("reproduce", help="run the paper's scenarios and write every figure")
    r.add_argument("--out", required=True)
    r.add_argument("--dtype", choices=("float32", "float64"))
    r.add_argument("--no-figures", action="store_true")
    add_figure_args(r)
    r.set_defaults(fn=cmd_reproduce)
    a = sub.add_parser("animate", help="animated replay (world + camera view) as GIF or MP4")
    a.add_argument("source", help="a run folder / trajectory.npz written by simulate, or a scenario name/file")
    a.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    a.add_argument("--fps", type=int, default=20)
    a.add_argument("--speed", type=float, default=1.0, help="playback speed (simulated s per real s)")
    a.add_argument("--max-frames", dest="max_frames", type=int, default=None, help="cap on the number of frames")
    a.add_argument("--gains", metavar="FILE", help="with a scenario source: replace its gains by " + GAINS_HELP)
    a.set_defaults(fn=cmd_animate)
    c = sub.add_parser("compare", help="compare the FTIBVSC with the baselines (default: on Case I and Case II), "
                                       "or gain sets on one scenario (--gains)")
    c.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="scenario names or files (default: case1 case2; with --gains: exactly one)")
    c.add_argument("--out", required=True)
    c.add_argument("--gains", action="append", metavar="FILE",
                   help="compare gain sets instead of controllers: " + GAINS_HELP + "; repeat it for each set "
                        "(the scenario's own gains are included as 'initial')")
    c.add_argument("--label", action="append", metavar="NAME",
                   help="a label for each --gains, in order (default: the file's name or folder)")
    c.add_argument("--duration", type=float, help="simulated time (s)")
    c.add_argument("--assumption1", choices=("refuse", "flag"), default="refuse", help=A1_HELP)
    add_figure_args(c)
    c.set_defaults(fn=cmd_compare)
    from ftibvs_jax import design_cli  # `ftibvs design` (boundary design, eq. (31) inverted)
    design_cli.add_parser(sub)
    args = p.parse_args(argv)

    use_figure_args(args)

    def body():
        try:
            return args.fn(args)
        except OSError as exc:  # e.g. the disk filled up or the folder vanished during the run
            where = f" ({exc.filename})" if exc.filename else ""
            raise ValueError(f"{exc.strerror or exc}{where}") from None
    # simulate, reproduce, animate and compare rewrite their folder: Ctrl-C says "rerun"
    return run_main("ftibvs", body, argv, resumable=False, errors=(ValueError, RuntimeError), error_prefix="error: ")


if __name__ == "__main__":
    sys.exit(main())
