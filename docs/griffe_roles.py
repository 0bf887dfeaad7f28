"""griffe extension: the docstrings' reStructuredText roles as Markdown code.

The code's docstrings name other objects the Sphinx way (:class:`ScanResult`,
:func:`~fzascan.pipeline.refine.distance_uncertainty_mm`) and quote code as ``x``;
mkdocstrings renders docstrings as Markdown, where both would show their markup. This turns a
role into the code span of its target (a ``~`` target by its last component, as Sphinx shows
it) and a double-backquoted literal into a single-backquoted one. ``mkdocs.yml`` loads it as
the Python handler's extension.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?[a-z]+:`(~?)([^`<]+?)(?:\s*<([^>`]+)>)?`")
LITERAL = re.compile(r"``([^`]+)``")


def markdown(text: str) -> str:
    def role(m: re.Match[str]) -> str:
        tilde, title, target = m.groups()
        name = (target or title).strip()
        if target is None and tilde:
            name = name.rsplit(".", 1)[-1]
        return f"`{title.strip() if target else name}`"

    return LITERAL.sub(r"`\1`", ROLE.sub(role, text))


class SphinxRolesAsCode(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)
