"""The ``ftibvs design`` subcommand: the boundary design of ``ftibvs_jax.design`` from the
command line (values from flags or a scenario file; the report; the ``[boundary]`` table or
a whole scenario written with --out)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .checks import number, short
from .design import (DELTA_DEFAULTS, OBSTACLE_GAIN_KEYS, apply_to_scenario, design_boundary, design_obstacles,
                     desired_pixel)
from .scenarios import NAMES, dumps, parse, read_toml, scenario_path
from .study.files import atomic_write, check_out_file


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
    o = d.add_argument_group("obstacle terms (18)-(28): delta_*, kappa_p, k1, k2, line0 (proposed, scaled from Case II)")
    o.add_argument("--speed", type=float, help="the leader's top speed v_l (m/s; default: the largest |v| of the "
                   "--from, else the --base scenario's [leader] schedule)")
    o.add_argument("--control-period", dest="control_period", type=float,
                   help="controller period T_c (s; default: the --from / --base scenario's, else 0.01)")
    o.add_argument("--line0", choices=("segment", "line"),
                   help="Line 0 of a written scenario (default: the --from scenario's, else \"segment\", measured "
                        "better on random obstacle fields; the paper's scenarios use \"line\")")
    o.add_argument("--propose", action="store_true",
                   help="use the proposed delta_*, kappa_p, k1, k2 even where the --from scenario has its own")
    d.add_argument("--out", help="write the [boundary] table (or, with --base, the scenario) to this file")
    d.set_defaults(fn=run)
    return d


def _scenario_doc(src: str, flag: str) -> dict:
    """The parsed scenario file of ``flag`` (--from / --base); the tables design reads
    ([camera], [robots], [boundary], [obstacles], [leader], [sim], [gains]) must be tables."""
    p = scenario_path(src) if src in NAMES else Path(src)
    if not p.exists():
        raise ValueError(f"no scenario {src!r}: not a shipped name ({', '.join(NAMES)}) and no such file")
    doc = read_toml(p)
    for t in ("camera", "robots", "boundary", "obstacles", "leader", "sim", "gains"):
        if t in doc and not isinstance(doc[t], dict):
            raise ValueError(f"{flag} {src}: [{t}] must be a table, got {type(doc[t]).__name__}")
    return doc


def _num(doc: dict, where: str, table: str, key: str):
    """``doc``'s ``table.key`` if it is there (a finite number, else a ValueError naming
    ``where``, the file, and the field), or None."""
    v = doc.get(table, {}).get(key)
    return None if v is None else number(f"{where}: {table}.{key}", v)


def _nums(doc: dict, where: str, table: str, key: str, shape):
    """``table.key`` as a list of numbers of ``shape`` ([3] a pose, [N, 2] obstacle centres,
    None: any length), or None when absent; anything else is a ValueError naming the field."""
    v = doc.get(table, {}).get(key)
    if v is None:
        return None
    is_num = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)
    rows = v if len(shape) == 2 and isinstance(v, list) else [v]
    a = None
    if isinstance(v, list) and all(isinstance(r, list) and all(is_num(x) for x in r) for r in rows):
        try:
            a = np.asarray(v, np.float64)
        except (ValueError, OverflowError):   # ragged rows; an integer beyond float64
            pass
    if a is None or a.ndim != len(shape) or any(n not in (None, m) for n, m in zip(shape, a.shape)) \
            or not np.isfinite(a).all():
        want = ", ".join("N" if n is None else str(n) for n in shape)
        raise ValueError(f"{where}: {table}.{key} must be a list of finite numbers of shape [{want}], "
                         f"got {short(v)}")
    return a.tolist()


def run(args) -> int:
    """Run ``ftibvs design`` from parsed arguments: print the report and write ``--out``.

    Returns 0, or 1 when Assumption 3 fails at the initial poses (then nothing is written).
    """
    if args.out is not None:
        check_out_file(args.out, example="designed.toml")   # before any work: not '', not a folder, a writable folder
    src = _scenario_doc(args.from_, "--from") if args.from_ else {}
    fw, bw = f"--from {args.from_}", f"--base {args.base}"
    bd = lambda k: _num(src, fw, "boundary", k)
    vals = _values(args, src, fw)
    # the box and beta(0) are re-derived unless given explicitly (a --from file's box is not copied)
    box = {k: getattr(args, k) for k in ("m_min", "m_max", "n_min", "n_max")}
    deltas = {k: bd(k) for k in DELTA_DEFAULTS if bd(k) is not None}
    base = _scenario_doc(args.base, "--base") if args.base else {}
    leader0, follower0, obstacles = _initial_poses(args, src, base, fw, bw)
    speed, speed_src, tc = _speed_and_period(args, src, base, fw, bw)
    prop, deltas, gains, line0, kept = _obstacle_terms(args, src, fw, vals, deltas, speed, tc)
    des = design_boundary(**vals, **box, beta0=args.beta0, allow_below_collision=args.allow_below_collision,
                          leader0=leader0, follower0=follower0, obstacles=obstacles, **deltas)
    print(des.report())
    print(f"leader speed v_l = {speed:g} m/s ({speed_src}), control period {tc:g} s")
    print(prop.report())
    for k in kept:
        print(f"  note: {k}")
    text = des.toml() + ("# and for the scenario's [gains] and [sim] (ftibvs design --base writes them):\n"
                         + "".join(f"#   {k} = {gains[k]!r}\n" for k in OBSTACLE_GAIN_KEYS)
                         + f"#   line0 = \"{line0}\"\n")
    if args.base:
        text = _scenario_text(args, base, bw, des, vals, gains, line0, leader0, follower0)
    if args.out and not des.ok:
        print(f"not written: {args.out} (Assumption 3 fails at the initial poses; fix them or the design)")
    elif args.out:
        out = Path(args.out)
        atomic_write(out, text)           # a unique temporary name, removed if the write fails
        print(f"wrote {out}")
    else:
        print(text, end="")
    return 0 if des.ok else 1


_FLAGS = {"a_m": "--focal or --a-m", "a_n": "--focal or --a-n", "width": "--width", "height": "--height",
          "m0": "--m0", "n0": "--n0", "r_l": "--r-l", "r_f": "--r-f", "h": "--h", "m_d": "--desired or --desired-at",
          "n_d": "--desired or --desired-at", "beta_inf_m": "--beta-inf", "beta_inf_n": "--beta-inf",
          "epsilon": "--epsilon"}


def _pick(v, default):
    return default if v is None else v


def _values(args, src: dict, fw: str) -> dict:
    """The camera, robot and boundary numbers of ``design_boundary``: each flag, else the
    --from scenario's value (the image size twice its principal point, the desired pixel
    from --desired-at); a ValueError names the flags still missing."""
    cam = lambda k: _num(src, fw, "camera", k)
    rob = lambda k: _num(src, fw, "robots", k)
    bd = lambda k: _num(src, fw, "boundary", k)
    width = _pick(args.width, None if cam("m0") is None else 2 * cam("m0"))
    height = _pick(args.height, None if cam("n0") is None else 2 * cam("n0"))
    vals = {"a_m": _pick(args.a_m, _pick(args.focal, cam("a_m"))), "a_n": _pick(args.a_n, _pick(args.focal, cam("a_n"))),
            "width": width, "height": height,
            "m0": _pick(args.m0, _pick(cam("m0"), None if width is None else width / 2)),
            "n0": _pick(args.n0, _pick(cam("n0"), None if height is None else height / 2)),
            "r_l": _pick(args.r_l, rob("r_l")), "r_f": _pick(args.r_f, rob("r_f")), "h": _pick(args.h, rob("h")),
            "m_d": args.desired[0] if args.desired else bd("m_d"),
            "n_d": args.desired[1] if args.desired else bd("n_d"),
            "beta_inf_m": args.beta_inf[0] if args.beta_inf else bd("beta_inf_m"),
            "beta_inf_n": args.beta_inf[1] if args.beta_inf else bd("beta_inf_n"),
            "epsilon": _pick(args.epsilon, bd("epsilon"))}
    if args.desired_at:
        if args.desired:
            raise ValueError("give --desired or --desired-at, not both")
        if None not in (vals["a_m"], vals["a_n"], vals["m0"], vals["n0"], vals["h"]):
            vals["m_d"], vals["n_d"] = desired_pixel(*args.desired_at, **{k: vals[k] for k in (
                "a_m", "a_n", "m0", "n0", "h")})
    missing = sorted({_FLAGS[k] for k, v in vals.items() if v is None})
    if missing and src:   # a --from scenario that lacks them: name its missing fields
        table = lambda k: "camera" if k in ("a_m", "a_n", "m0", "n0", "width", "height") else \
            "robots" if k in ("r_l", "r_f", "h") else "boundary"
        fields = sorted(f"{table(k)}.{k}" for k, v in vals.items() if v is None)
        raise ValueError(f"{fw} lacks {', '.join(fields)}: give {', '.join(missing)}")
    if missing:
        raise ValueError(f"ftibvs design needs {', '.join(missing)} (or --from SCENARIO to take them from a file)")
    return vals


def _initial_poses(args, src: dict, base: dict, fw: str, bw: str) -> tuple:
    """(leader0, follower0, obstacles) at which Assumption 3 is checked, where the scenario
    will start: the given poses, else those of --from, else those of --base (with that
    file's obstacles); (None, None, ...) when a pose is missing."""
    pose = lambda k: _pick(getattr(args, k), _pick(_nums(src, fw, "robots", k, (3,)), _nums(base, bw, "robots", k, (3,))))
    leader0, follower0 = pose("leader0"), pose("follower0")
    obstacles = None
    ob, ow = (base, bw) if args.base else (src, fw)
    radii = _nums(ob, ow, "obstacles", "radii", (None,))
    if radii:
        centers = _nums(ob, ow, "obstacles", "centers", (len(radii), 2))
        if centers is None:
            raise ValueError(f"{ow}: obstacles.centers is missing (one [x, y] per radius)")
        obstacles = (centers, radii)
    if leader0 is None or follower0 is None:
        leader0 = follower0 = None
    return leader0, follower0, obstacles


def _speed_and_period(args, src: dict, base: dict, fw: str, bw: str) -> tuple:
    """(v_l (m/s), where it came from, T_c (s)): the flags, else the --from then the --base
    scenario's (the largest |v| of its [leader] schedule), else Case II's 1 m/s and 0.01 s."""
    speed, speed_src = args.speed, "--speed"
    for doc, w in ((src, fw), (base, bw)):
        if speed is None and doc.get("leader", {}).get("v") is not None:
            speed = max(abs(x) for x in _nums(doc, w, "leader", "v", (None,)))
            speed_src = f"the largest [leader] v of {w}"
    if speed is None:
        speed, speed_src = 1.0, "Case II's (give --speed)"
    tc = args.control_period
    for doc, w in ((src, fw), (base, bw)):
        if tc is None:
            tc = _num(doc, w, "sim", "control_period")
    return speed, speed_src, 0.01 if tc is None else tc


def _obstacle_terms(args, src: dict, fw: str, vals: dict, deltas: dict, speed: float, tc: float) -> tuple:
    """(proposal, deltas, gains, line0, notes): the obstacle terms proposed for this camera,
    follower and leader speed (``design_obstacles``), where a --from file's own values are
    kept (as every other value is) unless --propose; a note for each value kept."""
    line0 = args.line0 or src.get("sim", {}).get("line0") or "segment"
    prop = design_obstacles(a_m=vals["a_m"], a_n=vals["a_n"], m0=vals["m0"], n0=vals["n0"], m_d=vals["m_d"],
                            n_d=vals["n_d"], h=vals["h"], r_f=vals["r_f"], speed=speed, control_period=tc,
                            line0=line0)
    gains = {k: prop.values[k] for k in OBSTACLE_GAIN_KEYS}
    kept = []
    if args.propose:
        deltas = {}
    for k in DELTA_DEFAULTS:
        if k in deltas and deltas[k] != prop.values[k]:
            kept.append(f"{k} = {deltas[k]:g} kept from {fw} (proposed {prop.values[k]:g})")
    for k in OBSTACLE_GAIN_KEYS:
        g = None if args.propose else _num(src, fw, "gains", k)
        if g is not None:
            gains[k] = g
            if g != prop.values[k]:
                kept.append(f"{k} = {g:g} kept from {fw} (proposed {prop.values[k]:g})")
    if args.line0 is None and "line0" in src.get("sim", {}) and line0 != "segment":
        kept.append(f"line0 = \"{line0}\" kept from {fw} (proposed \"segment\" for your own scenarios)")
    return prop, prop.boundary | deltas, gains, line0, kept


def _scenario_text(args, base: dict, bw: str, des, vals: dict, gains: dict, line0: str, leader0, follower0) -> str:
    """The --base scenario with the designed camera, robots, boundary, obstacle gains and
    line0, as TOML text (parsed first: a ValueError names --base)."""
    camera = {"a_m": vals["a_m"], "a_n": vals["a_n"], "m0": vals["m0"], "n0": vals["n0"]}
    robots = {"r_l": vals["r_l"], "r_f": vals["r_f"], "h": vals["h"]}
    if leader0 is not None:
        robots |= {"leader0": list(map(float, leader0)), "follower0": list(map(float, follower0))}
    doc = apply_to_scenario(base, des, camera=camera, robots=robots)
    doc["gains"] = dict(doc.get("gains", {})) | gains
    doc["sim"] = dict(doc.get("sim", {})) | {"line0": line0}
    if "camera_model" in base:
        doc["camera_model"] = dict(doc["camera"])
        print("note: [camera_model] (the camera the controller assumes) is written equal to the designed "
              "[camera]: a later edit of [camera] alone makes them differ (a calibration error); edit "
              "both, or delete [camera_model] to use [camera] for both")
    try:
        sc, cfg, meta = parse(doc)
    except ValueError as exc:
        raise ValueError(f"{bw}: {exc}") from None
    meta = dict(meta, description=f"{meta.get('description', '')} [designed by ftibvs design]".strip())
    if args.out:
        meta["name"] = Path(args.out).stem
    return dumps(sc, cfg, meta)
