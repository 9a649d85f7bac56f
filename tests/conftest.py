"""Shared fixtures: small synthetic ScanNet++ roots generated in a temporary directory."""

from __future__ import annotations

import os
from dataclasses import replace

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from instrack.synth import SynthConfig, synthesize  # noqa: E402

#: the configuration of the shared tiny dataset (tests assert exact counts against synth output)
TINY = SynthConfig(faces=6000, frames=120, width=96, height=72, n_objects=8, dslr_frames=12,
                   dslr_width=110, dslr_height=74)

#: a smaller scene still (no DSLR), for tests that write roots of their own
SMALL = replace(TINY, frames=60, dslr_frames=0, n_objects=5)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    """A 3-scene synthetic root (2 train, 1 val) and the synthesizer's per-scene summaries."""
    root = tmp_path_factory.mktemp("scannetpp")
    summaries = synthesize(root, n_scenes=3, seed=7, cfg=TINY)
    return root, summaries


@pytest.fixture(scope="session")
def tiny_extracted_root(tmp_path_factory):
    """The same 3 scenes with the iPhone stream extracted (rgb/*.jpg, depth/*.png,
    rgb_masks/*.png) instead of the release form (rgb.mkv, depth.bin, rgb_mask.mkv)."""
    from dataclasses import replace

    root = tmp_path_factory.mktemp("scannetpp_extracted")
    summaries = synthesize(root, n_scenes=3, seed=7, cfg=replace(TINY, release_form=False))
    return root, summaries


@pytest.fixture(scope="session")
def pipeline_out(tiny_root, tmp_path_factory):
    """The default pipeline's per-scene stages run once over the tiny root (seed 0)."""
    from instrack.cli import main

    root, _ = tiny_root
    out = tmp_path_factory.mktemp("pipeline")
    assert main(["run", "--scannetpp", str(root), "--out", str(out), "--quiet"]) == 0
    return out


#: object ids above 255 (the real L3DD validation file targets ids up to 288)
IDS = [256 + 97 * k for k in range(8)] + [1000, 288]
#: labels of ScanNet++'s instance classes (objects of other labels get no prompt)
LABELS = ["chair", "table", "lamp", "sofa", "bed", "shelf", "cabinet", "monitor",
          "office chair", "bookshelf"]


@pytest.fixture(scope="session")
def mixed_lengths(tmp_path_factory):
    """A split whose samples differ in length (the targets policy: as long as their targets
    are visible), object ids above 255 in one scene, pixel-to-face members: (output root, its
    base folder)."""
    from dataclasses import replace

    from instrack.cli import main

    base = tmp_path_factory.mktemp("mixed")
    spec = [{"scene_id": "c0000000c1", "split": "nvs_sem_val", "frames": 120,
             "objects": [{"id": i, "label": lab} for i, lab in zip(IDS, LABELS)]},
            {"scene_id": "c0000000c2", "split": "nvs_sem_val", "frames": 120}]
    synthesize(base / "root", spec=spec, cfg=replace(TINY, dslr_frames=0))
    out = base / "out"
    assert main(["run", "--scannetpp", str(base / "root"), "--out", str(out), "--quiet",
                 "--with-pix2face"]) == 0
    return out, base


#: fixtures that synthesize scenes or run the pipeline: a test using one is in the full suite
#: only (``make test``); the rest are the fast tier (``make test-fast``, the edit loop)
SLOW_FIXTURES = {"tiny_root", "tiny_extracted_root", "pipeline_out", "reference_run",
                 "bench_report", "l3dd_root", "text_run", "trained", "installed", "dense",
                 "big_ids", "mixed_lengths", "browse_dataset"}
SLOW_MODULES = {"test_install", "test_ray", "test_text", "test_fuzz", "test_learned",
                "test_realdata", "test_release", "test_golden"}


def pytest_configure(config):
    # doctor's cost models are cached under XDG_CACHE_HOME: the tests' own, never the user's
    import tempfile

    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="instrack-test-cache-")
    config.addinivalue_line("markers", "slow: synthesizes scenes or runs the pipeline (not in "
                            "make test-fast)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        uses = set(getattr(item, "fixturenames", ())) | {
            v for v in params.values() if isinstance(v, str)}  # fixtures named by parameter
        if SLOW_FIXTURES & uses or item.module.__name__.rsplit(".", 1)[-1] in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
