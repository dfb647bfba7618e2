"""`ftibvs-sweep SPEC --out DIR`: run or resume a Monte-Carlo sweep (docs/results.md, "Monte-Carlo sweeps").

SPEC is a spec TOML file or the name of a shipped spec (sweeps/specs/NAME.toml).
Rerunning the same command resumes an interrupted sweep (finished chunks are skipped);
rerunning it with a larger ``--n`` grows a finished sweep (scenario i does not depend on
n: its chunks are kept). Ctrl-C stops it with one line giving the command that resumes.
On CPU, ``--devices N`` shards the batch over N host devices (one per core); it must be
given before JAX initialises, which this CLI does for you (same as
XLA_FLAGS=--xla_force_host_platform_device_count=N).
The run owns OUT while it runs (``OUT/.ftibvs.lock``): a second sweep started into the same
folder stops at once with one line.
Multi-host: ``--coordinator HOST:PORT --num-processes P --process-id I`` calls
jax.distributed.initialize in each process (same command otherwise).
"""
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    """The arguments of ``ftibvs-sweep``."""
    from ftibvs_jax.plotting import add_figure_args  # --format, --dpi
    from ftibvs_jax.study import add_version, shipped_names
    ap = argparse.ArgumentParser(prog="ftibvs-sweep", description=__doc__.splitlines()[0])
    add_version(ap)
    ap.add_argument("spec", help="spec TOML path, or a shipped spec name: "
                    + shipped_names(Path(__file__).parent / "specs"))
    ap.add_argument("--out", required=True, help="output folder (resumed if it holds the same sweep)")
    ap.add_argument("--n", type=int, default=None, help="override the spec's n (a larger n grows a finished sweep)")
    ap.add_argument("--seed", type=int, default=None, help="override the spec's seed (another sweep)")
    ap.add_argument("--duration", type=float, default=None, help="override [sim] duration (s; another sweep)")
    ap.add_argument("--chunk-size", type=int, default=None, help="scenarios per chunk (default: the spec's)")
    ap.add_argument("--devices", type=int, default=None, help="CPU host devices (one per core)")
    ap.add_argument("--no-plots", action="store_true", help="skip the figures")
    add_figure_args(ap)
    ap.add_argument("--no-progress", action="store_true", help="no progress line")
    ap.add_argument("--coordinator", default=None, help="jax.distributed coordinator HOST:PORT")
    ap.add_argument("--coordinator-timeout", type=int, default=300, metavar="S",
                    help="seconds to wait for every process to join the coordinator (default 300)")
    ap.add_argument("--num-processes", type=int, default=None)
    ap.add_argument("--process-id", type=int, default=None)
    ap.add_argument("--export-failures", dest="export_failures", type=int, default=0, metavar="K",
                    help="after the run, write the first K failed scenarios to OUT/failures/*.toml "
                         "(replay or animate them with ftibvs simulate / ftibvs animate)")
    ap.add_argument("--controllers", default=None,
                    help="comma-separated controller names to compare (one sub-sweep each in OUT/<name>); "
                         "default: the spec's `controllers` list, if any")
    return ap


def main(argv=None) -> int:
    from ftibvs_jax.plotting import use_figure_args  # --format, --dpi
    from ftibvs_jax.study import run_main
    a = _parser().parse_args(argv)
    use_figure_args(a)
    from ftibvs_jax import checks

    def flags():   # the flags no loader reads: one line and exit 2, before JAX starts
        for flag, v, lo, hi, what in (("--devices", a.devices, 1, 4096, "CPU host devices"),
                                      ("--export-failures", a.export_failures, 0, 2 ** 32, "failures"),
                                      ("--num-processes", a.num_processes, 1, 2 ** 20, "processes"),
                                      ("--process-id", a.process_id, 0, 2 ** 20, "process index")):
            if v is not None:
                checks.integer(flag, v, lo=lo, hi=hi, what=what)
    rc = run_main("ftibvs-sweep", flags, argv)
    if rc:
        return rc
    import jax
    if a.devices:
        jax.config.update("jax_num_cpu_devices", int(a.devices))
    if a.coordinator:
        if not 1 <= a.coordinator_timeout <= 86400:
            print(f"ftibvs-sweep: --coordinator-timeout must be in [1, 86400] s, got {a.coordinator_timeout}",
                  file=sys.stderr)
            return 2
        # (past the timeout the runtime aborts the process: this line says what it waited for)
        print(f"ftibvs-sweep: waiting up to {a.coordinator_timeout} s for {a.num_processes} processes at "
              f"the coordinator {a.coordinator}", file=sys.stderr, flush=True)
        jax.distributed.initialize(coordinator_address=a.coordinator, num_processes=a.num_processes,
                                   process_id=a.process_id, initialization_timeout=a.coordinator_timeout)
    jax.config.update("jax_enable_x64", True)
    from ftibvs_jax.study.files import claim_folder, folder_lock, out_path

    from .runner import compare_controllers, run_sweep
    from .spec import load_spec

    def body():
        out_path(a.out)
        overrides = {k: v for k, v in (("seed", a.seed), ("sim.duration", a.duration)) if v is not None}
        spec = load_spec(a.spec, overrides)
        names = a.controllers.split(",") if a.controllers else spec.controllers
        kw = dict(chunk_size=a.chunk_size, progress=not a.no_progress, n=a.n, plots=not a.no_plots)
        main_proc = jax.process_index() == 0     # the other processes of a jax.distributed run share its lock
        with folder_lock(a.out) if main_proc else contextlib.nullcontext():
            if names:
                if main_proc:       # OUT holds one sweep folder per controller: a kind of its own
                    claim_folder(a.out, "sweep-controllers", None, {"name": spec.name, "controllers": list(names)})
                compare_controllers(spec, a.out, names, **kw)
            else:
                table = run_sweep(spec, a.out, **kw)
                if a.export_failures:
                    from .export import export_scenarios
                    paths = export_scenarios(spec, f"{a.out}/failures", table=table,
                                             max_failures=a.export_failures, n=a.n)
                    print("\n".join(["exported:"] + paths))
    # a ValueError is one line and exit 2; Ctrl-C one line with the command that resumes (exit 130)
    # an OSError while writing (a read-only folder, a full disk) is one line too
    return run_main("ftibvs-sweep", body, argv, resumable=True, errors=(ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())
