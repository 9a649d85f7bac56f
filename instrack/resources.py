"""Where the package's data files are: the JSON Schemas and the pipeline files.

In a wheel (or ``pip install .``) they are package data under ``instrack/_data/`` (copied
there by ``setup.py``); in a source checkout they are the repository's top-level
``schemas/`` and ``pipelines/``.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """``schemas`` or ``pipelines``: the installed copy if there is one, else the checkout's."""
    installed = _PACKAGE / "_data" / name
    if installed.is_dir():
        return installed
    return _PACKAGE.parent / name
