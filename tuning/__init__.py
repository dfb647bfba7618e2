"""Gradient-based tuning of the FTIBVSC gains through batched, checkpointed rollouts.

Python API::

    import jax; jax.config.update("jax_enable_x64", True)
    from tuning import load_config, build_problem, train, run_cmaes, evaluate
    prob = build_problem(load_config("tuning/configs/case1_tracking.toml"))
    res = train(prob.config, "runs/case1", problem=prob)        # resumable
    cma = run_cmaes(prob, 5 * res["rollouts"])
    tables = evaluate(prob, {"paper": prob.theta0, "gradient": res["best_theta"]})

or the whole pipeline: ``tuning.cli.run(CONFIG, OUT)`` / ``ftibvs-tune CONFIG --out OUT``.
optax is imported here (tuning only, design §2); matplotlib only inside the figure
functions; pycma (``cma``) only inside ``run_cmaes``.
"""
from .objective import Objective, Weights, make_weights, value_and_grad
from .params import ParamSpec, make_spec
from .config import TuneConfig, load_config
from .problem import Problem, ScenarioSet, build_problem, build_set
from .train import make_optimizer, read_log, train
from .cmaes import run_cmaes
from .evaluate import evaluate, format_tables, write_figures

__all__ = ["Objective", "Weights", "make_weights", "value_and_grad", "ParamSpec", "make_spec",
           "Problem", "ScenarioSet", "TuneConfig", "build_problem", "build_set", "load_config", "make_optimizer",
           "read_log", "train", "run_cmaes", "evaluate", "format_tables", "write_figures"]
