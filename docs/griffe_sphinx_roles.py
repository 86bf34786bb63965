"""Griffe extension for the site: Sphinx roles in docstrings (``:class:`~a.B```) become code spans.

The package's docstrings are reST; mkdocstrings' Sphinx-style parser reads their field lists
(``:param x:``, ``:return:``) but leaves inline roles as literal text. This turns
``:meth:`update``` into ```update``` and ``:class:`~reliability_wrapper.taps.TapSpec``` into
```TapSpec``` (a ``~`` keeps only the last name, as Sphinx shows it).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:meth|func|class|mod|data|attr|exc|obj|const):`(~?)([^`]+)`")


def _code(match: re.Match[str]) -> str:
    name = match.group(2).strip()
    return f"`{name.rsplit('.', 1)[-1] if match.group(1) else name}`"


def strip_roles(text: str) -> str:
    """``text`` with every Sphinx cross-reference role replaced by a code span."""
    return ROLE.sub(_code, text)


class SphinxRoles(griffe.Extension):
    """Rewrite the roles of every docstring once it is loaded."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = strip_roles(obj.docstring.value)
