"""Node loss on a two-node Ray cluster on this machine (loopback only): the worker node's
raylet is killed mid-run; the run completes (Ray reschedules its tasks), its units ran on
both nodes, nothing is half-written, and the shards equal the local pool's."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_runner import tree_digest

HERE = Path(__file__).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray(env, *args, timeout=120):
    r = subprocess.run([sys.executable, str(HERE / "raynode.py"), *args], env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]


def _pids(pattern: str) -> list[int]:
    r = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
    return [int(p) for p in r.stdout.split()]


@pytest.fixture
def cluster(tmp_path):
    """A head and a worker node, 2 CPUs each, every process on 127.0.0.1; torn down by their
    own ports (``ray stop`` would kill every Ray process on the machine)."""
    env = dict(os.environ, RAY_AUTH_MODE="disabled", RAY_USAGE_STATS_ENABLED="0")
    port, worker_nm = _free_port(), _free_port()
    import tempfile

    temp = Path(tempfile.mkdtemp(prefix="rc", dir="/tmp"))  # Unix socket paths stay short
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=2", "--disable-usage-stats",
              f"--temp-dir={temp}"]
    _ray(env, "start", "--head", f"--port={port}", "--include-dashboard=false", *common)
    _ray(env, "start", f"--address=127.0.0.1:{port}", f"--node-manager-port={worker_nm}",
         *common)
    yield SimpleCluster(f"127.0.0.1:{port}", worker_nm, env, temp)
    for pid in _pids(str(temp)):
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass
    import shutil

    shutil.rmtree(temp, ignore_errors=True)


class SimpleCluster:
    def __init__(self, address, worker_nm, env, temp):
        self.address, self.worker_nm, self.env, self.temp = address, worker_nm, env, temp

    def kill_worker_node(self) -> int:
        """SIGKILL the worker node's raylet (and with it the node): its pids."""
        pids = _pids(f"node.manager.port={self.worker_nm}")
        for pid in pids:
            os.kill(pid, 9)
        return len(pids)


def test_a_lost_node_costs_nothing(tiny_root, pipeline_out, cluster, tmp_path):
    root, _ = tiny_root
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "instrack.cli", "run", "--scannetpp", str(root), "--out",
           str(out), "--quiet", "--executor", "ray", "--ray-address", cluster.address]
    proc = subprocess.Popen(cmd, env=cluster.env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None and \
            len(list(out.glob("scenes/*/*/_SUCCESS.json"))) < 3:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before a node could be lost"
    done_before = len(list(out.glob("scenes/*/*/_SUCCESS.json")))
    assert cluster.kill_worker_node() >= 1
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr[-3000:]
    rep = json.loads((out / "run_report.json").read_text())
    nodes = {r["worker"].split("ray-node ")[-1] for r in rep["results"] if r.get("worker")}
    assert len(nodes) == 2, nodes  # units ran on both nodes, the lost one included
    assert done_before < 12 and len(rep["results"]) == 12
    assert not list(out.glob("scenes/*/.*")), "a unit was left half-written"
    assert tree_digest(out / "scenes") == tree_digest(pipeline_out / "scenes")
    assert tree_digest(out / "shards") == tree_digest(pipeline_out / "shards")
