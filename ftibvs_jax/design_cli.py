"""The ``ftibvs design`` subcommand: the boundary design of ``ftibvs_jax.design`` from the
command line (values from flags or a scenario file; the report; the ``[boundary]`` table or
a whole scenario written with --out)."""
from __future__ import annotations

import argparse
from pathlib import Path

from .design import DELTA_DEFAULTS, apply_to_scenario, design_boundary, desired_pixel
from .scenarios import NAMES, dumps, parse, read_toml, scenario_path
from .study.files import atomic_write


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``ftibvs design`` on an argparse subparsers object."""
    d = subparsers.add_parser(
        "design", help="derive the [boundary] table (box (10), beta(0), (31)) from a camera and two robots",
        description="Derive the FOV box (10) with the collision bound, beta(0) and the admissible intervals "
                    "of (31); check Assumption 3; write the [boundary] table (or a whole scenario with --base).")
    d.add_argument("--from", dest="from_", metavar="SCENARIO",
                   help="take every value not given below from this scenario (name or TOML)")
    d.add_argument("--base", metavar="SCENARIO",
                   help="write a complete scenario: this one with the designed camera, robots and boundary")
    g = d.add_argument_group("camera (px)")
    g.add_argument("--width", type=float, help="image width (px)")
    g.add_argument("--height", type=float, help="image height (px)")
    g.add_argument("--focal", type=float, help="a_m = a_n (px)")
    g.add_argument("--a-m", dest="a_m", type=float)
    g.add_argument("--a-n", dest="a_n", type=float)
    g.add_argument("--m0", type=float, help="principal point (default width / 2)")
    g.add_argument("--n0", type=float, help="principal point (default height / 2)")
    r = d.add_argument_group("robots (m)")
    r.add_argument("--r-l", dest="r_l", type=float, help="leader safe radius (m)")
    r.add_argument("--r-f", dest="r_f", type=float, help="follower safe radius (m)")
    r.add_argument("--h", type=float, help="feature height above the optical centre (m)")
    r.add_argument("--leader0", type=float, nargs=3, metavar=("X", "Y", "TH"))
    r.add_argument("--follower0", type=float, nargs=3, metavar=("X", "Y", "TH"))
    b = d.add_argument_group("boundary (px)")
    b.add_argument("--desired", type=float, nargs=2, metavar=("M_D", "N_D"), help="desired pixel")
    b.add_argument("--desired-at", dest="desired_at", type=float, nargs=2, metavar=("X", "Y"),
                   help="or: the desired position of the leader's feature in the follower frame (5), "
                        "X m ahead and Y m to the left")
    b.add_argument("--beta-inf", dest="beta_inf", type=float, nargs=2, metavar=("M", "N"))
    b.add_argument("--epsilon", type=float)
    for k in ("m_min", "m_max", "n_min", "n_max"):
        b.add_argument("--" + k.replace("_", "-"), dest=k, type=float)
    b.add_argument("--beta0", type=float, nargs=4, metavar=("ML", "MH", "NL", "NH"))
    b.add_argument("--allow-below-collision", action="store_true",
                   help="accept an n_min below the collision bound (as the paper's Sec. V does)")
    d.add_argument("--out", help="write the [boundary] table (or, with --base, the scenario) to this file")
    d.set_defaults(fn=run)
    return d


def _scenario_doc(src: str) -> dict:
    p = scenario_path(src) if src in NAMES else Path(src)
    if not p.exists():
        raise ValueError(f"no scenario {src!r}: not a shipped name ({', '.join(NAMES)}) and no such file")
    return read_toml(p)


def run(args) -> int:
    """Run ``ftibvs design`` from parsed arguments: print the report and write ``--out``.

    Returns 0, or 1 when Assumption 3 fails at the initial poses (then nothing is written).
    """
    src = _scenario_doc(args.from_) if args.from_ else {}
    cam, rob, bd = src.get("camera", {}), src.get("robots", {}), src.get("boundary", {})
    pick = lambda v, default: default if v is None else v
    a_m = pick(args.a_m, pick(args.focal, cam.get("a_m")))
    a_n = pick(args.a_n, pick(args.focal, cam.get("a_n")))
    width = pick(args.width, 2 * cam["m0"] if "m0" in cam else None)
    height = pick(args.height, 2 * cam["n0"] if "n0" in cam else None)
    vals = {"a_m": a_m, "a_n": a_n, "width": width, "height": height,
            "m0": pick(args.m0, cam.get("m0", None if width is None else width / 2)),
            "n0": pick(args.n0, cam.get("n0", None if height is None else height / 2)),
            "r_l": pick(args.r_l, rob.get("r_l")), "r_f": pick(args.r_f, rob.get("r_f")), "h": pick(args.h, rob.get("h")),
            "m_d": args.desired[0] if args.desired else bd.get("m_d"),
            "n_d": args.desired[1] if args.desired else bd.get("n_d"),
            "beta_inf_m": args.beta_inf[0] if args.beta_inf else bd.get("beta_inf_m"),
            "beta_inf_n": args.beta_inf[1] if args.beta_inf else bd.get("beta_inf_n"),
            "epsilon": pick(args.epsilon, bd.get("epsilon"))}
    flag = {"a_m": "--focal or --a-m", "a_n": "--focal or --a-n", "width": "--width", "height": "--height",
            "m0": "--m0", "n0": "--n0", "r_l": "--r-l", "r_f": "--r-f", "h": "--h", "m_d": "--desired or --desired-at",
            "n_d": "--desired or --desired-at", "beta_inf_m": "--beta-inf", "beta_inf_n": "--beta-inf", "epsilon": "--epsilon"}
    if args.desired_at:
        if args.desired:
            raise ValueError("give --desired or --desired-at, not both")
        if None not in (vals["a_m"], vals["a_n"], vals["m0"], vals["n0"], vals["h"]):
            vals["m_d"], vals["n_d"] = desired_pixel(*args.desired_at, **{k: vals[k] for k in (
                "a_m", "a_n", "m0", "n0", "h")})
    missing = sorted({flag[k] for k, v in vals.items() if v is None})
    if missing:
        raise ValueError(f"ftibvs design needs {', '.join(missing)} (or --from SCENARIO to take them from a file)")
    # the box and beta(0) are re-derived unless given explicitly (a --from file's box is not copied)
    box = {k: getattr(args, k) for k in ("m_min", "m_max", "n_min", "n_max")}
    deltas = {k: bd[k] for k in DELTA_DEFAULTS if k in bd}
    # Assumption 3 is checked where the scenario will start: the given poses, else those of
    # --from, else those of --base (with that file's obstacles)
    base = _scenario_doc(args.base) if args.base else {}
    leader0 = pick(args.leader0, pick(rob.get("leader0"), base.get("robots", {}).get("leader0")))
    follower0 = pick(args.follower0, pick(rob.get("follower0"), base.get("robots", {}).get("follower0")))
    obstacles = None
    if (base or src).get("obstacles", {}).get("radii"):
        ob = (base or src)["obstacles"]
        obstacles = (ob["centers"], ob["radii"])
    if leader0 is None or follower0 is None:
        leader0 = follower0 = None
    des = design_boundary(**vals, **box, beta0=args.beta0, allow_below_collision=args.allow_below_collision,
                          leader0=leader0, follower0=follower0, obstacles=obstacles, **deltas)
    print(des.report())
    text = des.toml()
    if args.base:
        camera = {"a_m": vals["a_m"], "a_n": vals["a_n"], "m0": vals["m0"], "n0": vals["n0"]}
        robots = {"r_l": vals["r_l"], "r_f": vals["r_f"], "h": vals["h"]}
        if leader0 is not None:
            robots |= {"leader0": list(map(float, leader0)), "follower0": list(map(float, follower0))}
        doc = apply_to_scenario(base, des, camera=camera, robots=robots)
        if "camera_model" in base:
            doc["camera_model"] = dict(doc["camera"])
        sc, cfg, meta = parse(doc)
        meta = dict(meta, description=f"{meta.get('description', '')} [designed by ftibvs design]".strip())
        if args.out:
            meta["name"] = Path(args.out).stem
        text = dumps(sc, cfg, meta)
    if args.out and not des.ok:
        print(f"not written: {args.out} (Assumption 3 fails at the initial poses; fix them or the design)")
    elif args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(out, text)
        print(f"wrote {out}")
    else:
        print(text, end="")
    return 0 if des.ok else 1
