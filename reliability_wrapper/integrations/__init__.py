"""Adapters for RL libraries: ``integrations.sb3`` (stable-baselines3), ``integrations.torchrl`` and
``integrations.gymnasium`` (the guard's env wrapper).

Importing this package imports neither library; import the submodule you need.
Each submodule fails at import with a one-line install hint when its library is absent.
"""

from __future__ import annotations

import importlib.util

__all__ = ["available"]


def available(library: str) -> bool:
    """Whether ``library`` ("stable_baselines3" or "torchrl") can be imported, without importing it.

    :param library: the top-level package name.
    :return: ``True`` if it is installed.
    """
    return importlib.util.find_spec(library) is not None
