"""The tracker interface: an external tracker through ``bench run --model module:Name``, and
SAM 2 through it (random weights at a reduced size: wiring, not quality)."""

import json
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from instrack.bench.trackers import Tracker, TrackInput, make_tracker, model_name
from instrack.cli import main
from instrack.data import Sample
from instrack.errors import DataError
from instrack.masks import encode_rle

N, H, W, REF = 5, 72, 96, 2


class Centre(Tracker):
    """An external tracker defined here: the middle of every frame, whatever the prompt."""

    name = "centre"
    version = 3

    def track(self, inp):
        m = np.zeros(inp.rgb[0].shape[:2], bool)
        m[H // 4: 3 * H // 4, W // 4: 3 * W // 4] = True
        return [m] * inp.n_frames


def test_an_external_tracker_runs_through_the_benchmark(pipeline_out, tmp_path):
    """``--model test_trackers:Centre``: predictions written, resumed and scored like the
    built-in models', the row named by the tracker, its version in run.json."""
    report = tmp_path / "r"
    args = ["bench", "run", "--dataset", str(pipeline_out), "--split", "val", "--report",
            str(report), "--model", "test_trackers:Centre,copy", "--workers", "2"]
    assert main(args) == 0
    res = json.loads((report / "results.json").read_text())
    # the floors run first by default, beside the models asked for
    assert set(res) == {"empty", "reference-only", "centre", "copy"}
    assert res["centre"]["overall"]["n"] > 10 and res["empty"]["overall"]["s_miou"] == 0.0
    run = json.loads((report / "predictions" / "centre" / "run.json").read_text())
    assert run["model"] == "test_trackers:Centre" and run["model_version"] == 3
    pred = sorted((report / "predictions" / "centre" / "masks").glob("*.json"))
    assert pred and json.loads(pred[0].read_text())["masks"][0]["size"] == [H, W]
    assert main(["bench", "score", "--dataset", str(pipeline_out), "--split", "val",
                 "--predictions", str(report / "predictions" / "centre"), "--report",
                 str(tmp_path / "s")]) == 0
    again = json.loads((tmp_path / "s" / "results.json").read_text())["centre"]
    assert again["overall"] == res["centre"]["overall"]
    assert main(args) == 0  # resumed: every prediction already there
    assert json.loads((report / "results.json").read_text()) == res


def test_the_docs_tracker_recipes_run(pipeline_out, tmp_path, monkeypatch):
    """docs/benchmark.md's worked examples, both forms (a prompt at a time; a sample's prompts at
    once), saved as mytrackers.py on the path, through bench run: the whole-sample one, the
    reference mask on every frame, scores as ``copy`` does."""
    import sys

    from recipes import recipe

    blocks = [recipe("tracker").code, recipe("tracker-sample").code]
    (tmp_path / "mytrackers.py").write_text("\n\n".join(blocks))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path) + ":" + ":".join(sys.path))
    assert main(["bench", "run", "--model", "mytrackers:Centre,mytrackers:Still,copy",
                 "--dataset", str(pipeline_out), "--split", "val", "--report",
                 str(tmp_path / "r"), "--samples", "2"]) == 0
    res = json.loads((tmp_path / "r" / "results.json").read_text())
    assert res["centre"]["first_samples"] == 2 and res["centre"]["overall"]["n"] > 0
    assert res["still"]["overall"] == res["copy"]["overall"]
    assert res["still"]["overall"] != res["centre"]["overall"]


def test_bad_model_specs_are_named():
    for spec, msg in (("nosuch", "unknown model 'nosuch'"),
                      ("no_such_module:X", "does not load"),
                      ("test_trackers:N", "not a subclass")):
        with pytest.raises(DataError, match=msg):
            model_name(spec)
    with pytest.raises(DataError, match="needs --checkpoint"):
        make_tracker("learned", {})


def test_a_tracker_returning_the_wrong_masks_is_named():
    class Short(Tracker):
        name = "short"

        def track(self, inp):
            return [np.zeros((H, W), bool)] * (inp.n_frames - 1)

    inp = TrackInput(_sample(), _prompts()[0], SimpleNamespace(n=N))
    with pytest.raises(DataError, match="returned 4 masks for prompt p_mask of a 5-frame"):
        Short().predict_rles([inp], None)


# ---------------------------------------------------------------------------------------------
# SAM 2 (the sam2 extra)
def _sample() -> Sample:
    """Five frames of a bright box moving right on a dark background, as a shard sample."""
    members, frames = {}, []
    for k in range(N):
        img = np.full((H, W, 3), 30, np.uint8)
        img[20:50, 10 + 6 * k:40 + 6 * k] = (220, 180, 60)
        members[f"f{k:03d}.jpg"] = cv2.imencode(".jpg", img)[1].tobytes()
        frames.append({"frame_id": f"frame_{k:06d}", "cam_to_world": np.eye(4).tolist(),
                       "camera": {"model": "PINHOLE", "width": W, "height": H,
                                  "params": [80.0, 80.0, 48.0, 36.0]}})
    return Sample("s_0000", {"frames": frames, "prompts": [], "objects": []}, members)


def _prompts():
    m = np.zeros((H, W), bool)
    m[20:50, 22:52] = True
    base = {"ref_frame": REF, "object_ids": [1], "clip": 0}
    return [dict(base, prompt_id="p_mask", type="mask", mask=encode_rle(m)),
            dict(base, prompt_id="p_box", type="box", box=[22, 20, 51, 49]),
            dict(base, prompt_id="p_point", type="point", points=[[30.5, 35.5], [40.5, 25.5]])]


def _sam2(dtype: str = "float32"):
    import sam2  # noqa: F401 - the sam2 extra: make setup installs it (a failure, never a skip)

    return make_tracker("sam2", {"random_weights": "true", "sam2_image_size": "128",
                                 "device": "cpu", "sam2_dtype": dtype})


@pytest.fixture(scope="module")
def sam2_tracker():
    return _sam2()


@pytest.fixture(scope="module", params=["float32", "bfloat16"])
def sam2_each_dtype(request):
    """SAM 2 in each arithmetic (bfloat16 is emulated where the CPU lacks it: slower)."""
    return _sam2(request.param)


def test_sam2_is_refused_without_weights_unless_asked():
    with pytest.raises(DataError, match="needs --checkpoint FILE .* or --random-weights"):
        make_tracker("sam2", {"sam2_config": "sam2.1_hiera_t"})


def test_sam2_wiring_with_random_weights(sam2_tracker, monkeypatch):
    """What SAM 2's architecture guarantees with any weights: the mask prompt comes back on
    the reference frame (it is used as that frame's output); clicks and boxes reach the
    predictor in the frame's pixel coordinates and, after SAM 2's own normalisation, at the
    model's input size; every frame gets a mask, the frames before the reference included."""
    p = sam2_tracker.predictor
    calls, visited = [], []
    add, propagate = p.add_new_points_or_box, p.propagate_in_video

    def spy_add(state, frame_idx, obj_id, **kw):
        calls.append((frame_idx, kw))
        out = add(state, frame_idx, obj_id, **kw)
        calls[-1] += (state["point_inputs_per_obj"][0][frame_idx]["point_coords"].numpy(),)
        return out

    def spy_propagate(state, **kw):
        for k, ids, logits in propagate(state, **kw):
            visited.append(k)
            yield k, ids, logits

    monkeypatch.setattr(p, "add_new_points_or_box", spy_add)
    monkeypatch.setattr(p, "propagate_in_video", spy_propagate)
    sample, prompts = _sample(), _prompts()
    inputs = [TrackInput(sample, pr, SimpleNamespace(n=N, depths=None)) for pr in prompts]
    rles = sam2_tracker.predict_rles(inputs, None)
    assert [len(r) for r in rles] == [N] * 3 and all(r["size"] == [H, W] for rl in rles
                                                      for r in rl)
    from instrack.masks import decode_rle

    got = decode_rle(rles[0][REF])
    want = decode_rle(prompts[0]["mask"])
    assert (got & want).sum() / (got | want).sum() >= 0.95
    for p_ in range(3):  # forward from the reference, then back to the first frame
        assert sorted(set(visited[p_ * (N + 1):(p_ + 1) * (N + 1)])) == list(range(N))
    (f_box, kw_box, coords_box), (f_pt, kw_pt, coords_pt) = calls
    assert f_box == f_pt == REF
    np.testing.assert_array_equal(kw_box["box"], [22, 20, 52, 50])
    np.testing.assert_array_equal(kw_pt["points"], [[30.5, 35.5], [40.5, 25.5]])
    np.testing.assert_array_equal(kw_pt["labels"], [1, 1])
    scale = np.array([128 / W, 128 / H], np.float32)
    np.testing.assert_allclose(coords_box[0], np.array([[22, 20], [52, 50]]) * scale, rtol=1e-6)
    np.testing.assert_allclose(coords_pt[0], np.array(kw_pt["points"]) * scale, rtol=1e-6)


def test_sam2_through_bench_run_and_score(sam2_tracker, pipeline_out, tmp_path):
    """``bench run --model sam2 --random-weights`` writes predictions that ``bench score``
    scores the same (the box prompts of the split's first sample: random weights are slow on a
    CPU)."""
    report = tmp_path / "r"
    common = ["--dataset", str(pipeline_out), "--split", "val", "--samples", "1", "--types",
              "box"]
    assert main(["bench", "run", "--model", "sam2", "--sam2-config", "sam2.1_hiera_t"]
                + common + ["--report", str(report)]) == 2  # no weights, no --random-weights
    assert main(["bench", "run", "--model", "sam2", "--random-weights", "--sam2-image-size",
                 "128", "--device", "cpu", "--report", str(report)] + common) == 0
    res = json.loads((report / "results.json").read_text())["sam2"]
    assert res["first_samples"] == 1 and res["box"]["n"] == res["overall"]["n"] > 0
    assert res["point"]["n"] == res["text"]["n"] == res["mask"]["n"] == 0
    run = json.loads((report / "predictions" / "sam2" / "run.json").read_text())
    assert run["random_weights"] is True and run["sam2_config"] == "sam2.1_hiera_t"
    from instrack.bench.sam2 import resolve_dtype

    # the default: float32 on every CPU, recorded in run.json and the report
    assert run["sam2_dtype"] == "float32" and run["sam2_dtype_requested"] == "float32"
    assert resolve_dtype("float32", "cpu") == "float32"
    assert res["model_record"]["sam2_dtype"] == run["sam2_dtype"]
    assert f"precision {run['sam2_dtype']}" in (report / "results.md").read_text()
    assert main(["bench", "score", "--predictions", str(report / "predictions" / "sam2"),
                 "--report", str(tmp_path / "s")] + common) == 0
    again = json.loads((tmp_path / "s" / "results.json").read_text())["sam2"]
    assert again["overall"] == res["overall"]


def test_sam2_tracks_a_samples_prompts_together_as_alone(sam2_each_dtype, monkeypatch):
    """A sample's frames are encoded once for all of its prompts, and each prompt's masks are
    the ones it gets tracked on its own (SAM 2's one-frame cache: every frame encoded again),
    bit for bit: the cached features are the ones SAM 2 computes on a miss. Prompts on other
    reference frames too. In float32 and in bfloat16 (where the first memory-attention
    layer's self-attention is remembered across prompts: the same answers)."""
    from instrack.bench.sam2 import SAM2

    sam2_tracker = sam2_each_dtype
    p = sam2_tracker.predictor
    encoded = []
    forward = p.forward_image

    def spy(img):
        encoded.append(1)
        return forward(img)

    monkeypatch.setattr(p, "forward_image", spy)
    sample = _sample()
    prompts = _prompts() + [dict(_prompts()[1], prompt_id="p_box0", ref_frame=0,
                                 box=[10, 20, 39, 49])]
    inputs = [TrackInput(sample, pr, SimpleNamespace(n=N, depths=None)) for pr in prompts]
    together = sam2_tracker.predict_rles(inputs, None)
    assert len(encoded) == N  # each frame once for the four prompts
    encoded.clear()
    monkeypatch.setattr(SAM2, "max_cached_frames", 0)  # SAM 2's own cache: one frame
    alone = [sam2_tracker.predict_rles([inp], None)[0] for inp in inputs]
    assert len(encoded) >= N * len(inputs)  # every frame again for every prompt
    assert together == alone


def test_sam2_tracks_each_distinct_input_once(sam2_tracker, monkeypatch):
    """Prompts that give SAM 2 the same input (a repeated box; a text prompt, whose input is the
    oracle reference mask, and the mask prompt of the same view) are tracked once, and each
    gets the masks it would get alone."""
    from instrack.bench.sam2 import SAM2, input_key

    sample, (mask, box, point) = _sample(), _prompts()
    text = dict(mask, prompt_id="p_text", type="text", text="the box")
    del text["mask"]
    prompts = [mask, box, point, dict(box, prompt_id="p_box2"), text,
               dict(box, prompt_id="p_box_other", box=[21, 20, 51, 49])]
    work = SimpleNamespace(n=N, depths=None)
    inputs = [TrackInput(sample, pr, work) for pr in prompts]
    inputs[4].__dict__["reference_mask"] = inputs[0].reference_mask.copy()  # its oracle view
    keys = [input_key(inp) for inp in inputs]
    assert keys[0] == keys[4] and keys[1] == keys[3] and len(set(keys)) == 4
    other_view = TrackInput(sample, dict(mask, ref_frame=0), work)
    assert input_key(other_view) != keys[0]
    tracked = []
    track_in = SAM2.track_in

    def spy(self, state, inp):
        tracked.append(inp.prompt["prompt_id"])
        return track_in(self, state, inp)

    monkeypatch.setattr(SAM2, "track_in", spy)
    together = sam2_tracker.predict_rles(inputs, None)
    assert tracked == ["p_mask", "p_box", "p_point", "p_box_other"]
    alone = [sam2_tracker.predict_rles([inp], None)[0] for inp in inputs]
    assert together == alone


def _attention_inputs(module, n_mem: int, n_ptr: int, seed: int = 0):
    import torch

    g = torch.Generator().manual_seed(seed)
    tokens = 64  # 8 x 8 image tokens: the 128 px input's stride-16 features
    q = torch.randn(1, tokens, module.q_proj.in_features, generator=g)
    kv = module.k_proj.in_features
    k = torch.randn(1, tokens * n_mem + n_ptr, kv, generator=g)
    v = torch.randn(1, tokens * n_mem + n_ptr, kv, generator=g)
    return q, k, v


@pytest.mark.parametrize("which", ["self_attn", "cross_attn_image"])
def test_sam2_fused_attention_is_sam2s(which):
    """The fused forward (instrack/bench/sam2_fused.py: chunked matmuls, the value projection
    after the attention when there is one head) gives SAM 2's own RoPEAttention output: to
    float rounding in float32, within bfloat16's precision in bfloat16. The modules are the
    built model's, with its random weights; the cross-attention with three memory frames and
    object-pointer tokens that skip the rotary encoding, as SAM 2 calls it."""
    import copy

    import torch

    from instrack.bench import sam2_fused

    tracker = _sam2("float32")
    layer = tracker.predictor.memory_attention.layers[1]
    original = getattr(layer, which)
    q, k, v = _attention_inputs(original, 3, 8)
    if which == "self_attn":
        k = v = q
        kw = {}
    else:
        kw = {"num_k_exclude_rope": 8}
    with torch.inference_mode():
        want = original(q, k, v, **kw)
        for dtype, tol in ((torch.float32, 1e-5), (torch.bfloat16, 3e-2)):
            fused = copy.deepcopy(original)
            fused.__class__, fused.compute_dtype = sam2_fused.fused_class(), dtype
            got = fused(q, k, v, **kw)
            assert got.dtype == want.dtype and got.shape == want.shape
            err = float((got - want).abs().max() / want.abs().max())
            assert err < tol, (dtype, err)
        assert sam2_fused.attend(q, q, q, torch.float32, chunk=5).shape == q.shape


def test_sam2_memo_answers_only_equal_inputs():
    """The first layer's remembered self-attention: a stored answer for inputs equal element
    for element, a new computation for any other input (one element changed), the oldest
    answer dropped past its size."""
    import torch

    from instrack.bench.sam2_fused import Memo

    memo = Memo(size=2)
    a, b = torch.arange(12.0).reshape(3, 4), torch.ones(3, 4)
    memo.put((a, b), "ab")
    assert memo.get((a.clone(), b.clone())) == "ab"
    changed = a.clone()
    changed[2, 3] += 1  # not on the fingerprint's stride: only the equality check sees it
    assert memo.get((changed, b)) is None and memo.get((b, a)) is None
    memo.put((b, a), "ba")
    memo.put((b, b), "bb")
    assert memo.get((a, b)) is None and memo.get((b, a)) == "ba"
    a += 1  # the memo holds its own copies
    assert memo.get((a - 1, b)) is None and memo.get((b, b)) == "bb"


def test_sam2_dtype_option(monkeypatch, caplog):
    """``--sam2-dtype``: float32 by default on every CPU (both ways, monkeypatched); ``auto``
    is bfloat16 where the CPU has it natively and float32 where it would be emulated, recorded
    with what was asked;
    bfloat16 asked for on a CPU without it warns with the expected slowdown; the bfloat16 model
    runs the fused memory attention; an unknown name is refused."""
    import logging

    import torch

    with pytest.raises(DataError, match="--sam2-dtype: one of auto, bfloat16, float32"):
        make_tracker("sam2", {"random_weights": "true", "sam2_dtype": "float16"})
    runs = {}
    caplog.set_level(logging.INFO, logger="instrack.bench.sam2")
    for native in (False, True):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda n=native: n)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        for asked in (None, "auto", "bfloat16"):
            caplog.clear()
            from instrack.bench.sam2 import SAM2

            opts = {"random_weights": "true", "sam2_image_size": "128", "device": "cpu"}
            t = SAM2.from_options(dict(opts, sam2_dtype=asked) if asked else opts)  # made anew
            layers = t.predictor.memory_attention.layers
            rec = t.run_record()
            runs[native, asked] = (rec["sam2_dtype"], rec["sam2_dtype_requested"],
                                   type(layers[0].cross_attn_image).__name__,
                                   "5 to 16 times slower" in caplog.text)
    assert runs == {(False, None): ("float32", "float32", "RoPEAttention", False),
                    (True, None): ("float32", "float32", "RoPEAttention", False),
                    (False, "auto"): ("float32", "auto", "RoPEAttention", False),
                    (False, "bfloat16"): ("bfloat16", "bfloat16", "FusedRoPEAttention", True),
                    (True, "auto"): ("bfloat16", "auto", "FusedRoPEAttention", False),
                    (True, "bfloat16"): ("bfloat16", "bfloat16", "FusedRoPEAttention", False)}
    assert layers[0].self_attn.memo is not None and layers[1].self_attn.memo is None
    fp32 = _sam2("float32")
    assert fp32.run_record()["sam2_dtype"] == "float32"
    assert all(type(la.cross_attn_image).__name__ == "RoPEAttention"
               for la in fp32.predictor.memory_attention.layers)


_FAULTS = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from instrack.bench.sam2_fused import keep_freed_memory
    assert keep_freed_memory()
rng = np.random.default_rng(0)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(200):  # SAM 2's pattern on a CPU: blocks of 1-30 MB made, filled and freed
    blocks = [np.ones(int(n), np.uint8) for n in rng.integers(1 << 20, 30 << 20, 4)]
    del blocks
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def test_sam2_on_a_cpu_keeps_freed_memory_for_reuse():
    """keep_freed_memory (called when SAM 2 is built for a CPU): blocks freed and made again
    come from the heap, not from the kernel, so the page faults of the same allocations fall
    (measured in fresh processes: the setting is process-wide)."""
    import subprocess
    import sys

    faults = {how: int(subprocess.run([sys.executable, "-c", _FAULTS, how], check=True,
                                      capture_output=True, text=True).stdout)
              for how in ("default", "tuned")}
    assert faults["tuned"] * 3 < faults["default"], faults
