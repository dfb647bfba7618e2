"""Gradient-based falsification of the FTIBVSC (issue 6): search valid scenarios
(Assumptions 1-3 kept) that make the exact law fail, against random sampling.

Modules: ``config`` (``load_config`` -> ``FalsifyProblem``), ``space`` (the box, points ->
scenarios, the assumptions), ``search`` (gradient search and random baseline),
``methods`` (the searches for rare failures of issue 20: many-start descent with restarts,
MALA on the tempered failure distribution, the cross-entropy method; ``[search] method``),
``failures`` (saved, replayable failures), ``estimate`` (the failure probability over a box:
cross-entropy importance sampling and plain Monte Carlo; its proposal families in
``proposals``), ``figures`` (the comparison figure), ``cli`` (``ftibvs-falsify``)."""
from .config import SEARCH_LEAVES, FalsifyProblem, Layout, load_config, make_layout
from .space import check, feasibility, from_box, sample_valid, to_box
from .search import Found, Trace, gradient_search, random_search, smooth_margin
from .failures import save_failure

__all__ = ["SEARCH_LEAVES", "FalsifyProblem", "Layout", "load_config", "make_layout", "check", "feasibility",
           "from_box", "sample_valid", "to_box", "Found", "Trace", "gradient_search", "random_search",
           "smooth_margin", "save_failure"]
