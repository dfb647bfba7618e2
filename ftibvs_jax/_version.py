"""The package version (the one place it is written: pyproject.toml reads it, so do
``ftibvs_jax.__version__`` and the toolbox's provenance and --version line). Imports nothing."""
__version__ = "0.1.0"
