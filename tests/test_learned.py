"""The learned reference model: the shards in a real training loop."""

import hashlib
import json

import pytest

from instrack.cli import main

torch = pytest.importorskip("torch")


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def trained(pipeline_out, tmp_path_factory):
    from instrack.bench.learned import TrainConfig, train

    work = tmp_path_factory.mktemp("learned")
    cfg = TrainConfig(epochs=3, max_steps=15, eval_prompts=10, resolution=64, frames=6)
    runs = [train(pipeline_out, "train", work / f"ck{k}.pt", cfg, 0, progress=False)
            for k in range(2)]
    return work, runs


def test_training_lowers_the_loss(trained):
    work, runs = trained
    r = runs[0]
    assert r["steps"] == 15 and r["prompts"] == 60
    assert r["eval_after"] < r["eval_before"]
    assert 1_000 < r["parameters"] <= 2_000_000
    assert (work / "ck0.loss.png").stat().st_size > 5000


def test_same_seed_same_checkpoint(trained, pipeline_out):
    work, runs = trained
    assert runs[0] == {**runs[1], "seconds": runs[0]["seconds"]}
    a = torch.load(work / "ck0.pt", weights_only=False)
    b = torch.load(work / "ck1.pt", weights_only=False)
    assert a["losses"] == b["losses"]
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert _sha(work / "ck0.pt") == _sha(work / "ck1.pt")
    manifest = pipeline_out / "shards" / "nvs_sem_train.json"
    assert a["manifest_sha256"] == _sha(manifest) and a["seed"] == 0
    assert a["config"]["resolution"] == 64


def test_learned_model_is_benchmarked_like_the_others(trained, pipeline_out, tmp_path):
    work, _ = trained
    assert main(["bench", "run", "--model", "lift,learned", "--checkpoint",
                 str(work / "ck0.pt"), "--dataset", str(pipeline_out), "--split", "val",
                 "--report", str(tmp_path), "--write-depth"]) == 0
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["learned"]["overall"]["n"] == r["lift"]["overall"]["n"] > 10
    assert 0 <= r["learned"]["overall"]["s_miou"] <= 100
    assert main(["bench", "score", "--dataset", str(pipeline_out), "--split", "val",
                 "--predictions", str(tmp_path / "predictions" / "learned"),
                 "--report", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "results.json").read_text())["learned"]
    assert again == r["learned"]
    assert main(["bench", "run", "--model", "learned", "--dataset", str(pipeline_out),
                 "--split", "val", "--report", str(tmp_path / "x")]) == 2  # no checkpoint
