"""Installed as a user installs it: a wheel built from the repository, in a fresh virtualenv,
run from a directory that is not the checkout.

The fresh environment gets instrack from the wheel only (``--no-deps``); its dependencies are
borrowed from the test environment through a ``.pth`` line, so the test needs no network for
them. What is checked is what a plain ``pip install .`` used to lose: the JSON Schemas, the
default pipeline file and the compiled packet kernel.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("install")
    wheels = tmp / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels),
                    str(REPO)], check=True, capture_output=True, text=True)
    wheel = next(wheels.glob("instrack-*.whl"))
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], check=True, capture_output=True, text=True
                          ).stdout.strip()
    (Path(site) / "_instrack_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, capture_output=True, text=True)
    return wheel, venv, tmp


def _run(venv, cwd, *args):
    env = dict(os.environ, PYTHONPATH="")
    return subprocess.run([str(venv / "bin" / "instrack"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_wheel_carries_schemas_pipeline_and_kernel(installed):
    wheel, _, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    schemas = {Path(n).name for n in names if n.startswith("instrack/_data/schemas/")}
    assert schemas == {p.name for p in (REPO / "schemas").glob("*.schema.json")}
    assert "instrack/_data/pipelines/default.toml" in names
    assert any(n.startswith("instrack/raster/_packets") and n.endswith(".so") for n in names)


def test_installed_package_runs_the_pipeline_and_the_benchmark(installed):
    _, venv, tmp = installed
    work = tmp / "work"
    work.mkdir()
    where = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import instrack, instrack.schemas as s, instrack.pipeline as p; "
                            "from instrack.stages.prompts import BUNDLED_CLASSES as c; "
                            "print(instrack.__file__); print(s.SCHEMA_DIR); print(p.PIPELINE_DIR); "
                            "print(c if c.is_file() else 'missing')"],
                           cwd=work, capture_output=True, text=True, check=True,
                           env=dict(os.environ, PYTHONPATH="")).stdout.split()
    assert all(w.startswith(str(venv)) for w in where), where  # the wheel, not the checkout
    # (the last: ScanNet++'s instance classes, bundled for roots without metadata/)
    r = _run(venv, work, "synth", "root", "--scenes", "2", "--frames", "120", "--width", "64",
             "--height", "48", "--dslr-frames", "0", "--faces", "4000")
    assert r.returncode == 0, r.stderr
    r = _run(venv, work, "run", "--scannetpp", "root", "--out", "out", "--quiet")  # defaults
    assert r.returncode == 0, r.stderr
    assert "broken install" not in r.stderr  # the pipeline file was found
    for frames in (work / "out" / "scenes").glob("*/raster/frames.json"):
        # the wheel's compiled kernel is what --backend auto picked
        assert json.loads(frames.read_text())["sources"]["backend"] == "embree-packets"
    r = _run(venv, work, "bench", "run", "--model", "copy", "--dataset", "out", "--split", "val",
             "--report", "bench")
    assert r.returncode == 0, r.stderr
    r = _run(venv, work, "bench", "score", "--dataset", "out", "--split", "val",
             "--predictions", "bench/predictions/copy")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["copy"]["visual"]["n"] > 0


def test_the_install_recipe_installs_a_working_command(tmp_path):
    """docs/getting-started.md's install recipe, run as written from the checkout with HOME in a
    temporary directory. Its venv gets instrack alone (pip's own environment variables: no
    dependencies, no index, no build isolation); the dependencies are the test environment's,
    on PYTHONPATH, whose editable-install hook is not run there, so ``import instrack`` finds
    the package the recipe installed."""
    from recipes import run_bash

    deps = sysconfig.get_paths()["purelib"]
    # (PIP_NO_BUILD_ISOLATION takes pip's inverted boolean: "0" turns build isolation off)
    env = {"HOME": str(tmp_path), "PIP_NO_DEPS": "1", "PIP_NO_INDEX": "1",
           "PIP_NO_BUILD_ISOLATION": "0", "PYTHONPATH": deps,
           "PIP_DISABLE_PIP_VERSION_CHECK": "1",
           "PATH": "/usr/local/bin:/usr/bin:/bin"}
    p = run_bash("install", REPO, env, timeout=900)
    assert p.stdout.strip().splitlines()[-1] == f"instrack {instrack_version()}"
    venv = tmp_path / ".venvs" / "instrack"
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import instrack; "
                            "print(instrack.__file__)"], cwd=tmp_path, capture_output=True,
                           text=True, check=True, env={**env, "PYTHONPATH": deps}).stdout
    assert where.startswith(str(venv)), where


def instrack_version() -> str:
    import instrack

    return instrack.__version__
