"""Every output byte a function of the inputs and the config, on every host: the golden hashes
recorded once (``make golden``) are checked here on whatever machine runs the suite."""

from __future__ import annotations

import json

from golden import HASHES, build, digest, first_difference


def test_outputs_match_the_golden_hashes(tmp_path):
    expected = json.loads(HASHES.read_text())
    got = digest(*build(tmp_path))
    # the record covers the demo's dataset path: synthetic streams, maps, prompts, text,
    # every shard member (the LiDAR faults included), manifests, statistics, the card
    assert any(k.startswith("scannetpp/") and k.endswith("rgb.mkv") for k in expected)
    assert any(k.endswith(".lidar.png") and "::" in k for k in expected)
    assert any(k.endswith("text/text.json") for k in expected)
    assert "instrack/stats.json" in expected and "instrack/README.md" in expected
    assert first_difference(expected, got) is None, first_difference(expected, got)


def test_a_changed_byte_is_named_with_its_shard_member():
    expected = {"instrack/a.json": "1", "instrack/s.tar": "2", "instrack/s.tar::x.json": "3",
                "instrack/s.tar::y.png": "4"}
    got = dict(expected, **{"instrack/s.tar": "9", "instrack/s.tar::y.png": "8"})
    msg = first_difference(expected, got)
    assert "first file: instrack/s.tar" in msg and "first differing member: y.png" in msg
    assert first_difference(expected, dict(expected)) is None
    assert "missing: instrack/a.json" in first_difference(
        expected, {k: v for k, v in expected.items() if k != "instrack/a.json"})
