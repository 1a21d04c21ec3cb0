"""The settings of a config dataclass, read from the class itself: name, type, default and the
docstring written under each field (the nerfstudio / tyro convention)::

    epochs: int = 3
    \"\"\"Passes over the kept pairs (0: warm start only).\"\"\"

The docstrings are read from the class's source with :mod:`ast`, so this works wherever the ``.py``
files are installed (a checkout or a wheel). The command line's help texts and the test of
docs/presets.md read the settings from here.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import re
import textwrap
from dataclasses import dataclass


@dataclass(frozen=True)
class Setting:
    """One field of a config dataclass."""

    name: str
    type: str
    """The annotation as written in the source, e.g. ``"int | None"``."""
    default: object
    """Its value in the instance it was read from (a section of ``ProcessConfig()`` for the stages)."""
    doc: str
    """The field's docstring, its lines joined by spaces ("" where it has none)."""


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each annotated field of class ``cls``, by field name, read from its source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return docs


def settings_of(config) -> list[Setting]:
    """The fields of a config dataclass instance, in their order, with their values in ``config``."""
    docs = field_docs(type(config))
    return [Setting(f.name, f.type if isinstance(f.type, str) else f.type.__name__, getattr(config, f.name),
                    docs.get(f.name, "")) for f in dataclasses.fields(config)]


def setting(config, section: str | None, name: str) -> Setting:
    """Setting ``name`` of section ``section`` of ``config`` (a ProcessConfig; None: a top-level field)."""
    holder = getattr(config, section) if section else config
    return next(s for s in settings_of(holder) if s.name == name)


def plain_text(doc: str) -> str:
    """A docstring without its reStructuredText markup (``code``, :func:`name`), for help texts."""
    return re.sub(r":\w+:`([^`]*)`", r"\1", doc).replace("``", "")
