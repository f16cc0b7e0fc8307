"""Where the committed data lives: the meshes and the shipped policies.

In a source checkout (or an editable install) they are the top-level ``meshes/`` and
``policies/`` folders, their one source. A built wheel carries copies as package data under
``tripod/_data/`` (see ``pyproject.toml``), so ``pip install .`` run from any directory still
finds them. The tuned gaits are ordinary package data of :mod:`tripod.robot`.
"""

from __future__ import annotations

from pathlib import Path

#: The data kinds and what they hold.
KINDS = {"meshes": "committed meshes (.msh, .json, .stl)",
         "policies": "shipped policies (orbax checkpoints with config.json, eval.json)"}

_PACKAGE = Path(__file__).resolve().parent


def data_dir(kind: str) -> Path:
    """The folder of ``kind`` (one of :data:`KINDS`): the wheel's package data, else the source
    tree's top-level folder. Raises ``FileNotFoundError`` when neither exists."""
    if kind not in KINDS:
        raise ValueError(f"unknown data kind {kind!r}; known: {sorted(KINDS)}")
    for d in (_PACKAGE / "_data" / kind, _PACKAGE.parent / kind):
        if d.is_dir():
            return d
    raise FileNotFoundError(f"no {kind} folder found (looked in {_PACKAGE / '_data' / kind} "
                            f"and {_PACKAGE.parent / kind}); reinstall tripod")
