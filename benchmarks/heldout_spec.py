"""The held-out scenes of the learned model's figures (#47's protocol: 9 training scenes of
240 frames, 3 validation scenes with L3DD text), as a spec for ``instrack synth --spec``.

The validation scenes are three of the real L3DD validation file's ScanNet++ scenes with the
shortest videos (their own frame counts, so that the referring expressions' frame ranges lie
inside the pose list and text joins); the training scenes are the first nine others with
fewer than 40 annotated objects, 240 frames each (L3DD's frame ranges then fall outside: no
text there). Object ids and labels are L3DD's.

    python benchmarks/heldout_spec.py > heldout.json
    instrack synth H/scannetpp --spec heldout.json --seed 7 --workers 2
    instrack run --scannetpp H/scannetpp --out H/instrack --seed 7 --workers 2 \\
        --l3dd fixtures/l3dd_val_scannetpp.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

VAL = ("a24f64f7fb", "7bc286c1b6", "e398684d27")


def main() -> None:
    from instrack.l3ddspec import spec_from_l3dd

    l3dd = Path(__file__).parents[1] / "fixtures" / "l3dd_val_scannetpp.json"
    scenes = {s["scene_id"]: s for s in spec_from_l3dd(l3dd)}
    train = [k for k in scenes if k not in VAL and len(scenes[k]["objects"]) < 40][:9]
    out = [dict(scenes[k], split="nvs_sem_val") for k in VAL]
    out += [dict(scenes[k], split="nvs_sem_train", frames=240) for k in train]
    for s in out:
        s.pop("image_stride", None)
    json.dump({"scenes": out}, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
