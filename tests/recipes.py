"""The documentation's recipes: code blocks of ``docs/*.md`` and ``README.md`` whose first line
is ``# recipe: NAME``, in Python or bash. Tests run them as written; ``tests/test_docs.py``
checks that every recipe the documentation names is run by a test (through :func:`recipe`)."""

from __future__ import annotations

import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```(python|bash)\n(# recipe: ([\w-]+).*?)^```", re.S | re.M)


@dataclass(frozen=True)
class Recipe:
    name: str
    lang: str
    code: str
    page: Path


def all_recipes() -> dict[str, Recipe]:
    """recipe name -> Recipe, over every page; a name on two pages is an error."""
    out: dict[str, Recipe] = {}
    for page in PAGES:
        for lang, code, name in BLOCK.findall(page.read_text()):
            assert name not in out, f"recipe {name} is on {out[name].page.name} and {page.name}"
            out[name] = Recipe(name, lang, code, page)
    return out


def recipe(name: str) -> Recipe:
    r = all_recipes().get(name)
    assert r is not None, f"the documentation has no recipe {name}"
    return r


def run_python(name: str, ns: dict) -> dict:
    """Exec the recipe in ``ns`` (its free names, OUT, SPLIT, CACHE..., given there); the
    environment is restored after it (a recipe may set its cache's variable)."""
    r = recipe(name)
    env = dict(os.environ)
    try:
        exec(compile(r.code, f"{r.page.name} recipe {name}", "exec"), ns)
    finally:
        os.environ.clear()
        os.environ.update(env)
    return ns


def run_bash(name: str, cwd: Path, env: dict, timeout: float = 900) -> subprocess.CompletedProcess:
    """Run the recipe with ``bash -euo pipefail`` in ``cwd``; its variables come from ``env``
    (added to this process's environment). Fails the test with the recipe's output."""
    r = recipe(name)
    p = subprocess.run(["bash", "-euo", "pipefail", "-c", r.code], cwd=cwd,
                       env={**os.environ, **env}, capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, f"recipe {name} ({r.page.name}) exited {p.returncode}:\n" \
                              f"{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p
