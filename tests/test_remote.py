"""Training from where the dataset is published: the loader, verify and the benchmark over HTTP
(Python's own server, and one with Range requests that misbehaves on request) and over S3 (moto's
standalone server), against the local directory, byte for byte; a network's faults handled as
the local ones."""

from __future__ import annotations

import json
import time

import pytest

from httpserve import Server, env_set, start_moto
from instrack.cli import main
from instrack.data import InsTrack, torch_prompts
from instrack.errors import DataError

SPLIT = "nvs_sem_val"


def _samples(root, split=SPLIT, **kw):
    return [(s.key, s.members) for s in InsTrack(root, split, **kw).samples()]


def _prompts(root, split=SPLIT, **kw):
    return [(i.prompt["prompt_id"], [m.tobytes() for m in i.gt_masks], i.rgb[0].tobytes())
            for i in InsTrack(root, split, **kw).prompts()]


@pytest.fixture(scope="module")
def many(tiny_root, pipeline_out, tmp_path_factory):
    """The session's dataset packed again at 3 samples a shard: splits of several shards."""
    import shutil

    root, _ = tiny_root
    out = tmp_path_factory.mktemp("many") / "out"
    shutil.copytree(pipeline_out, out)
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet", "--stages",
                 "shards", "--max-count", "3"]) == 0
    assert len(list((out / "shards" / "nvs_sem_train").glob("*.tar"))) >= 3
    return out


@pytest.fixture(scope="module")
def plain(many):
    srv = Server(many)
    yield srv
    srv.stop()


@pytest.fixture()
def faulty(many):
    srv = Server(many, faulty=True)
    yield srv
    srv.stop()


def test_a_plain_http_server_gives_the_local_bytes(many, plain, capsys):
    assert _samples(plain.url + "/") == _samples(many)
    assert _prompts(plain.url, "val") == _prompts(many, "val")
    ds = InsTrack(plain.url, "train", shuffle=True, seed=3)
    assert len(ds) == len(InsTrack(many, "train"))
    ds.verify()
    assert main(["verify", "--dataset", plain.url]) == 0
    out = capsys.readouterr().out
    assert f"{SPLIT}: ok" in out and "dataset repository: ok" in out


def test_verify_streams_each_shard_against_its_checksum(many, plain):
    assert _samples(plain.url, verify=True) == _samples(many)


def test_a_dropped_connection_resumes_with_range_or_from_the_start(many, faulty):
    faulty.faults.drop_after, faulty.faults.drop_times = 5000, 2
    assert _samples(faulty.url) == _samples(many)
    ranged = [r for p, r in faulty.faults.requests if r]
    assert ranged and all(r.startswith("bytes=5000-") or r.startswith("bytes=10000-")
                          for r in ranged)


def test_a_server_without_ranges_is_read_again_from_the_start(many, plain, monkeypatch):
    """Python's own server ignores Range: a dropped stream is read again and what was already
    read is skipped (the drop injected in the client's socket read, once per shard)."""
    import http.client

    real = http.client.HTTPResponse.readinto
    dropped: set = set()

    def flaky(self, b):
        n = real(self, b)
        url = getattr(self, "url", None)
        if url and "/shards/" in url and url not in dropped and n:
            dropped.add(url)  # the first response of each shard drops after its first read
            raise ConnectionResetError("injected")
        return n

    monkeypatch.setattr(http.client.HTTPResponse, "readinto", flaky)
    assert _samples(plain.url) == _samples(many)
    assert dropped


def test_a_stopped_server_is_a_data_error_naming_the_shard(many):
    """The server goes away after three prompts, mid-shard (it sends 16 KiB every 10 ms): the
    iteration raises instrack's DataError naming the shard, within the retries' bound."""
    srv = Server(many, faulty=True)
    srv.faults.chunk, srv.faults.pace_s = 16384, 0.01
    ds = InsTrack(srv.url, "train")
    t0 = time.time()
    with pytest.raises(DataError) as err:
        for k, _ in enumerate(ds.prompts()):
            if k == 2:
                srv.stop()
    assert time.time() - t0 < 120
    assert "/shards/nvs_sem_train/instrack-nvs_sem_train-" in str(err.value)
    assert "attempts" in str(err.value)


def test_a_missing_shard_is_named_or_skipped_and_counted(many, faulty):
    shards = json.loads((many / "shards" / "nvs_sem_train.json").read_text())["shardlist"]
    assert len(shards) >= 1
    gone = f"shards/{shards[0]['url']}"
    faulty.faults.missing.add(gone)
    t0 = time.time()
    with pytest.raises(DataError, match="not found .HTTP 404"):
        _samples(faulty.url, "nvs_sem_train")
    assert time.time() - t0 < 5  # a 404 is not retried
    ds = InsTrack(faulty.url, "nvs_sem_train", handler="warn")
    with pytest.warns(UserWarning, match="404"):
        got = [s.key for s in ds.samples()]
    assert ds.skipped == 1 and gone in ds.errors[0]
    assert got == [s.key for s in InsTrack(many, "nvs_sem_train").samples()
                   if str(s.shard).endswith(shards[0]["url"]) is False]


def test_a_truncated_response_never_yields_a_partial_sample(many, faulty):
    first = json.loads((many / "shards" / f"{SPLIT}.json").read_text())["shardlist"][0]
    rel = f"shards/{first['url']}"
    faulty.faults.short.add(rel)
    local = _samples(many)
    got = []
    with pytest.raises(DataError, match="attempts") as err:
        for s in InsTrack(faulty.url, SPLIT, retries=2, backoff=0.05).samples():
            got.append((s.key, s.members))
    assert rel in str(err.value)
    assert got == local[:len(got)]  # whatever came out is whole and the local bytes


def test_a_slow_server_times_out_and_is_retried(many, faulty):
    faulty.faults.stall_s = 1.5
    t0 = time.time()
    with pytest.raises(DataError, match="attempts"):
        _samples(faulty.url, timeout=0.5, retries=1, backoff=0.05)
    assert time.time() - t0 < 30
    faulty.faults.stall_s = 0.2  # slow but within the timeout: the same bytes
    assert _samples(faulty.url, timeout=5) == _samples(many)


def test_the_cache_keeps_whole_checked_shards_by_checksum(many, faulty, tmp_path):
    cache = tmp_path / "cache"
    first = _samples(faulty.url, "nvs_sem_train", verify=True, cache_dir=cache)
    shards = json.loads((many / "shards" / "nvs_sem_train.json").read_text())["shardlist"]
    assert {p.name for p in cache.glob("*.tar")} == {f"{s['sha256']}.tar" for s in shards}
    assert not list(cache.glob(".*"))  # nothing half-written left
    faulty.faults.requests.clear()
    assert _samples(faulty.url, "nvs_sem_train", verify=True, cache_dir=cache) == first
    assert not [p for p, _ in faulty.faults.requests if p.startswith("shards/nvs_sem_train/")]
    small = tmp_path / "small"
    _samples(faulty.url, "nvs_sem_train", verify=True, cache_dir=small, cache_bytes=1)
    assert len(list(small.glob("*.tar"))) == 1  # evicted down to the newest


def test_an_interrupted_epoch_resumes_each_prompt_once_2_ranks_x_2_workers(many, plain):
    import torch

    every = {i.prompt["prompt_id"] for i in InsTrack(many, "train").prompts()}
    seen: list = []
    for rank in (0, 1):
        def loader(resume=None, rank=rank):
            ds = torch_prompts(plain.url, "train", seed=5, rank=rank, world_size=2,
                               resume=resume)
            return torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)

        last: dict = {}
        for k, item in enumerate(loader()):
            if k == 5:  # interrupted here: the sixth item never reached the trainer
                break
            seen.append(item["prompt_id"])
            last[item["consumer"]] = item["position"]
        for item in loader(resume=last):
            seen.append(item["prompt_id"])
    assert len(seen) == len(every) and set(seen) == every


def test_s3_gives_the_local_bytes_and_the_same_scores(many, tmp_path):
    proc, endpoint, env = start_moto()
    try:
        with env_set(env):
            import s3fs

            fs = s3fs.S3FileSystem()
            fs.mkdir("instrack-test")
            fs.put(str(many) + "/", "instrack-test/ds/", recursive=True)
            url = "s3://instrack-test/ds"
            assert _samples(url) == _samples(many)
            InsTrack(url, "train", verify=True).verify()
            assert main(["verify", "--dataset", url]) == 0
            assert main(["bench", "run", "--model", "copy", "--no-floors", "--dataset",
                         str(many), "--split", "val", "--report",
                         str(tmp_path / "r")]) == 0
            pred = str(tmp_path / "r" / "predictions" / "copy")
            for where, ds in (("local", str(many)), ("s3", url)):
                assert main(["bench", "score", "--dataset", ds, "--split", "val",
                             "--predictions", pred, "--report", str(tmp_path / where)]) == 0
            assert (tmp_path / "s3" / "results.md").read_text() == \
                (tmp_path / "local" / "results.md").read_text()
    finally:
        proc.kill()
        proc.wait()


def test_bench_score_over_http_writes_the_local_results(many, plain, tmp_path):
    assert main(["bench", "run", "--model", "lift", "--no-floors", "--dataset",
                 str(many), "--split", "val", "--report", str(tmp_path / "r")]) == 0
    pred = str(tmp_path / "r" / "predictions" / "lift")
    for where, ds in (("local", str(many)), ("http", plain.url)):
        assert main(["bench", "score", "--dataset", ds, "--split", "val", "--predictions",
                     pred, "--report", str(tmp_path / where)]) == 0
    assert (tmp_path / "http" / "results.md").read_text() == \
        (tmp_path / "local" / "results.md").read_text()


def test_show_and_browse_read_a_url_as_the_directory(many, plain, tmp_path):
    import filecmp

    for where, ds in (("local", str(many)), ("http", plain.url)):
        assert main(["show", "--dataset", ds, "--split", "val", "--random", "2", "--out",
                     str(tmp_path / f"sheets-{where}")]) == 0
        assert main(["browse", "--dataset", ds, "--split", "val", "--out",
                     str(tmp_path / f"site-{where}")]) == 0
    a, b = tmp_path / "sheets-local", tmp_path / "sheets-http"
    names = sorted(p.name for p in a.iterdir())
    assert names and names == sorted(p.name for p in b.iterdir())
    assert all(filecmp.cmp(a / n, b / n, shallow=False) for n in names)
    sa, sb = tmp_path / "site-local" / "data" / "s", tmp_path / "site-http" / "data" / "s"
    pages = sorted(p.name for p in sa.iterdir())
    assert pages and all(filecmp.cmp(sa / n, sb / n, shallow=False) for n in pages)


def test_the_docs_streaming_recipe(many, plain, tmp_path):
    from recipes import run_python

    ns = run_python("stream", {"URL": plain.url, "CACHE": tmp_path / "cache"})
    local = next(iter(InsTrack(many, "val").prompts()))
    assert ns["first"].prompt == local.prompt and ns["first"].rgb[0].tobytes() == \
        local.rgb[0].tobytes()
    assert len(list(ns["loader"])) == sum(1 for _ in InsTrack(many, "train").prompts())


def test_python_m_http_server_killed_after_three_prompts(many):
    """Issue #48's check as a user runs it: ``python -m http.server`` serving the directory;
    the same prompts, frames and masks as the directory; killed after three prompts, the
    iteration raises instrack's DataError naming a shard within 120 s."""
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind",
                             "127.0.0.1", "-d", str(many)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}/"
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        assert _prompts(url) == _prompts(many)
        InsTrack(url, SPLIT).verify()
        t0 = time.time()
        with pytest.raises(DataError) as err:
            for k, _ in enumerate(InsTrack(url, "nvs_sem_train").prompts()):
                if k == 2:
                    proc.kill()
                    proc.wait()
        assert time.time() - t0 < 120
        assert "/shards/nvs_sem_train/instrack-nvs_sem_train-" in str(err.value)
    finally:
        proc.kill()
        proc.wait()
