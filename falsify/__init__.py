"""Gradient-based falsification of the FTIBVSC (issue 6): search valid scenarios
(Assumptions 1-3 kept) that make the exact law fail, against random sampling."""
from .search import (SEARCH_LEAVES, Found, Layout, Problem, Trace, check, feasibility, gradient_search,
                     load_config, make_layout, random_search, sample_valid, save_failure, smooth_margin)

__all__ = ["SEARCH_LEAVES", "Found", "Layout", "Problem", "Trace", "check", "feasibility", "gradient_search",
           "load_config", "make_layout", "random_search", "sample_valid", "save_failure", "smooth_margin"]
