"""The Ray executor: a local loopback instance, byte-identical outputs, a worker killed."""

import json
from pathlib import Path

import killhook
from instrack.cli import main
from instrack.units import read_marker
from killhook import KillOnce

from test_runner import tree_digest

import ray  # (make test installs the ray extra: a missing Ray fails here)
import ray.cloudpickle


def _run(root, out, *extra, after_unit=None):
    return main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet", *extra],
                after_unit=after_unit)


def test_ray_matches_local_pool_and_survives_a_killed_worker(tiny_root, pipeline_out, tmp_path):
    root, summaries = tiny_root
    victim = summaries[1]["scene_id"]
    flag = tmp_path / "killed.flag"
    ray.cloudpickle.register_pickle_by_value(killhook)  # Ray's workers do not import tests/
    out = tmp_path / "ray"
    assert _run(root, out, "--executor", "ray", "--workers", "2",
                after_unit=KillOnce("raster", victim, str(flag))) == 0
    assert flag.exists(), "the worker was not killed"
    rep = json.loads((out / "run_report.json").read_text())
    assert all(r["status"] == "done" for r in rep["results"])
    assert tree_digest(out / "scenes") == tree_digest(pipeline_out / "scenes")
    for sp in ("nvs_sem_train", "nvs_sem_val"):
        assert (out / "shards" / f"{sp}.json").read_bytes() == \
            (pipeline_out / "shards" / f"{sp}.json").read_bytes()


def test_local_pool_retries_a_killed_worker(tiny_root, pipeline_out, tmp_path):
    root, summaries = tiny_root
    victim = summaries[0]["scene_id"]
    flag = tmp_path / "killed.flag"
    out = tmp_path / "pool"
    assert _run(root, out, "--workers", "2",
                after_unit=KillOnce("prompts", victim, str(flag))) == 0
    assert flag.exists()
    assert read_marker(out / "scenes" / victim / "prompts") is not None
    assert tree_digest(out / "scenes") == tree_digest(pipeline_out / "scenes")


def test_killed_unit_never_reads_complete(tiny_root, tmp_path, monkeypatch):
    """Serial executor: the kill takes the whole run down mid-unit."""
    import subprocess
    import sys

    root, summaries = tiny_root
    victim = summaries[2]["scene_id"]
    flag = tmp_path / "killed.flag"
    out = tmp_path / "serial"
    script = ("import sys; sys.path.insert(0, sys.argv[1]); from killhook import KillOnce; "
              "from instrack.cli import main; sys.exit(main(sys.argv[5:], "
              "after_unit=KillOnce(sys.argv[2], sys.argv[3], sys.argv[4])))")
    r = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent), "raster",
                        victim, str(flag), "run", "--scannetpp", str(root), "--out", str(out),
                        "--quiet"], capture_output=True)
    assert r.returncode == -9 and flag.exists()
    assert read_marker(out / "scenes" / victim / "raster") is None
    assert not (out / "scenes" / victim / "raster").exists()
    assert _run(root, out) == 0
    assert read_marker(out / "scenes" / victim / "raster") is not None


def test_ray_run_from_a_source_checkout_uses_the_drivers_package(tiny_root, pipeline_out,
                                                                  tmp_path, monkeypatch):
    """Run from a directory holding an ``instrack/`` checkout without the built kernel (a user
    who did ``pip install .`` and stayed in the clone): Ray would put that directory first on
    every worker's path. The workers run the driver's package all the same: same caster
    (``embree-packets``, resolved once by the driver), shards byte-identical to the local
    pool's."""
    import shutil

    import instrack

    root, _ = tiny_root
    checkout = tmp_path / "clone"
    shutil.copytree(Path(instrack.__file__).parent, checkout / "instrack",
                    ignore=shutil.ignore_patterns("*.so", "__pycache__"))
    monkeypatch.chdir(checkout)
    out = tmp_path / "ray"
    assert _run(root, out, "--executor", "ray", "--workers", "2") == 0
    for doc in out.glob("scenes/*/raster/frames.json"):
        assert json.loads(doc.read_text())["sources"]["backend"] == "embree-packets"
    assert tree_digest(out / "scenes") == tree_digest(pipeline_out / "scenes")
    for sp in ("nvs_sem_train", "nvs_sem_val"):
        assert (out / "shards" / f"{sp}.json").read_bytes() == \
            (pipeline_out / "shards" / f"{sp}.json").read_bytes()
