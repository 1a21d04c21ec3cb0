"""Depth networks: every prior follows :class:`cvd.models.base.DepthNet`.

The registry names the classes without importing them, so that the command line
can list the priors without loading torch.
"""

from __future__ import annotations

import importlib

from ..errors import CvdError

# name -> (module in cvd.models, class)
PRIORS = {"pydnet": ("pydnet", "PyDNet"), "fastmde": ("fastmde", "FastMDE"), "lapdepth-lite": ("lapdepth", "LapDepthLite")}


def prior_class(name: str) -> type:
    """The DepthNet subclass registered as ``name`` (``pydnet``, ``fastmde``, ``lapdepth-lite``)."""
    if name not in PRIORS:
        raise CvdError(f"unknown prior {name!r}", hint=f"use one of {', '.join(PRIORS)}")
    module, cls = PRIORS[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)


def build_prior(name: str):
    """A freshly initialised prior by its registry name."""
    return prior_class(name)()
