"""Pytree dataclass helper and array aliases.

Every numeric container of the library is a frozen dataclass registered with
``jax.tree_util.register_dataclass``: all fields are leaves (traced) unless a
field is declared with ``static_field()``; no validation runs in ``__post_init__``
so ``tree_map`` and ``vmap`` can rebuild instances with arbitrary leaves.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax

Array = Any  # a jax.Array or numpy array; shapes are given in docstrings


def static_field(**kwargs):
    """A dataclass field that is pytree metadata (hashable, not traced)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass registered as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls
