"""The split statistics of a packed run, as typed records: computed once by the packer
(:func:`instrack.pack.samples.build_splits`), written as ``stats.json``
(``schemas/stats.schema.json``), and read by everything that shows them (the dataset card, the
table a run prints, the pose-fit pictures, ``bench``'s progress bar) from these records, never
from the card's Markdown.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from ..stages.text import NOT_IN_RUN


#: the angle histogram's bins: 15 degrees wide, 0 to 180
ANGLE_BINS = tuple(range(0, 181, 15))
#: the mask-area histogram's bins: log10 pixels, 0 to 8 in steps of 0.25 (the last open)
AREA_STEP = 0.25
AREA_BINS = tuple(k * AREA_STEP for k in range(33))


@dataclass
class SplitStats:
    """One split of a packed run."""

    scenes: int = 0
    """scenes packed"""
    scenes_listed: int = 0
    """scenes the split's selection names (the split file's, or the run's own)"""
    not_downloaded: list = field(default_factory=list)
    """listed scenes with no ``data/<id>/`` folder"""
    skipped: dict = field(default_factory=dict)
    """{scene: why it was not packed}"""
    samples: int = 0
    shards: int = 0
    frames_in: int = 0
    frames_kept: int = 0
    objects: int = 0
    """prompted objects"""
    point: int = 0
    box: int = 0
    mask: int = 0
    text: int = 0
    """text prompts (joined referring expressions)"""
    subsample: dict = field(default_factory=dict)
    """{scene: {frames_in, usable, kept, keep_ratio, coverage}}"""
    pose_fit: dict = field(default_factory=dict)
    """{scene: :func:`instrack.pack.card.pose_fit_summary`}"""
    id_mismatches: dict = field(default_factory=dict)
    """{scene: segGroups whose id differs from their objectId}"""
    join: dict = field(default_factory=dict)
    """the text join report of the split's scenes (:func:`instrack.stages.text.split_report`)"""
    spread: dict = field(default_factory=dict)
    """{policy: :func:`spread_summary`} of the samples' viewpoint spread, for the run's
    sample-composition policy and for the one it did not use (the same scenes' kept frames)"""

    targets: dict = field(default_factory=dict)
    """what the prompts' samples hold of their targets (:func:`target_summary`): the absent
    share and the targets' own view spread, per prompt group"""
    not_prompted: dict = field(default_factory=dict)
    """{reason: objects visible in a kept frame that got no prompt}"""
    frames_per_sample: dict = field(default_factory=dict)
    """{"min", "max"}: the frames of the split's shortest and longest sample"""
    members: list = field(default_factory=list)
    """the per-frame members its samples hold (``jpg``, ``inst.png``, ...: ``fNNN.<member>``),
    in the order a sample holds them"""

    clip_frames: dict = field(default_factory=dict)
    """{scene: frames in its samples}"""
    prompted_objects: dict = field(default_factory=dict)
    """{scene: objects with a visual prompt}"""
    object_frames: list = field(default_factory=list)
    """[k]: (sample, object) pairs whose object is visible in k of the sample's frames"""
    mask_area_log10: list = field(default_factory=list)
    """masks (object, frame with pixels) per bin of log10 pixels over :data:`AREA_BINS`"""
    prompts_by_type: dict = field(default_factory=dict)
    prompts_by_source: dict = field(default_factory=dict)

    def count_sample(self, members: dict, meta: dict | None = None) -> None:
        """Note one packed sample: its member names (``json``, ``fNNN.<member>``) and, from its
        record, its scene's frames, its objects' visibility and its prompts."""
        per_frame = [k.split(".", 1) for k in members if k != "json"]
        n = len({f for f, _ in per_frame})
        lo, hi = self.frames_per_sample.get("min", n), self.frames_per_sample.get("max", n)
        self.frames_per_sample = {"min": min(lo, n), "max": max(hi, n)}
        for _, m in per_frame:
            if m not in self.members:
                self.members.append(m)
        if meta is None:
            return
        sid = meta["scene_id"]
        self.clip_frames[sid] = self.clip_frames.get(sid, 0) + len(meta["frames"])
        if len(self.mask_area_log10) < len(AREA_BINS) - 1:
            self.mask_area_log10 = [0] * (len(AREA_BINS) - 1)
        for o in meta["objects"]:
            k = sum(v > 0 for v in o["visible_px"])
            self.object_frames += [0] * (k + 1 - len(self.object_frames))
            self.object_frames[k] += 1
            for v in o["visible_px"]:
                if v > 0:
                    b = min(len(AREA_BINS) - 2, int(math.log10(v) / AREA_STEP))
                    self.mask_area_log10[b] += 1
        for p in meta["prompts"]:
            self.prompts_by_type[p["type"]] = self.prompts_by_type.get(p["type"], 0) + 1
            self.prompts_by_source[p["source"]] = self.prompts_by_source.get(p["source"], 0) + 1

    def add_scene(self, scene: str, subsample: dict, prompts: dict, pose_fit: dict,
                  mismatched: int, text_joined: int) -> None:
        """Count one packed scene from its stage records' statistics."""
        self.subsample[scene] = {k: subsample[k] for k in ("frames_in", "usable", "kept",
                                                           "keep_ratio", "coverage")}
        self.pose_fit[scene] = pose_fit
        if mismatched:
            self.id_mismatches[scene] = mismatched
        self.frames_in += subsample["frames_in"]
        self.frames_kept += subsample["kept"]
        self.objects += prompts["prompted_objects"]
        self.prompted_objects[scene] = prompts["prompted_objects"]
        self.point += prompts["point_prompts"]
        self.box += prompts["box_prompts"]
        self.mask += prompts["mask_prompts"]
        self.text += text_joined
        for why, n in prompts.get("not_prompted", {}).items():
            self.not_prompted[why] = self.not_prompted.get(why, 0) + n

    @property
    def downloaded(self) -> int:
        return self.scenes_listed - len(self.not_downloaded)

    @property
    def prompts(self) -> int:
        return self.point + self.box + self.mask + self.text




def spread_summary(values: list) -> dict:
    """Per-sample (view angle degrees, baseline metres) -> samples, angle p10 / median / p90,
    median baseline, and the angle histogram over :data:`ANGLE_BINS`."""
    import numpy as np

    if not values:
        return {"samples": 0}
    a = np.asarray([v[0] for v in values], float)
    b = np.asarray([v[1] for v in values], float)
    return {"samples": len(values),
            "angle_deg": {q: round(float(np.percentile(a, p)), 2)
                          for q, p in (("p10", 10), ("median", 50), ("p90", 90))},
            "baseline_m_median": round(float(np.median(b)), 3),
            "angle_hist": np.histogram(a, bins=ANGLE_BINS)[0].tolist()}


def target_summary(prompts: list) -> dict:
    """Per group (visual: point and box, text, overall) of the prompts' records
    (``frames_present`` / ``frames_absent`` / ``frames_sliver`` / ``target_spread_deg``): the
    prompts, their (prompt, frame) pairs by kind, the absent share, and the targets' own view
    spread (per prompt the widest angle between frames that show its target) p10 / median /
    p90 with its histogram over :data:`ANGLE_BINS`."""
    import numpy as np

    out = {}
    for group, types in (("visual", ("point", "box")), ("text", ("text",)),
                         ("overall", ("point", "box", "text"))):
        sel = [p for p in prompts if p["type"] in types and "frames_present" in p]
        if not sel:
            out[group] = {"prompts": 0}
            continue
        pres = sum(p["frames_present"] for p in sel)
        absent = sum(p["frames_absent"] for p in sel)
        sliver = sum(p["frames_sliver"] for p in sel)
        a = np.asarray([p["target_spread_deg"] for p in sel], float)
        out[group] = {"prompts": len(sel), "frames_present": pres, "frames_absent": absent,
                      "frames_sliver": sliver,
                      "absent_share": round(absent / max(1, pres + absent + sliver), 4),
                      "spread_deg": {q: round(float(np.percentile(a, p)), 2)
                                     for q, p in (("p10", 10), ("median", 50), ("p90", 90))},
                      "spread_hist": np.histogram(a, bins=ANGLE_BINS)[0].tolist()}
    return out


#: the key of stats.json that holds the run's own record (no split is named with brackets)
RUN_KEY = "(run)"


@dataclass
class RunStats:
    """Every split of a packed run, and the text records that matched none of its scenes."""

    splits: dict = field(default_factory=dict)
    """{split name: SplitStats}, in the run's order"""
    join_outside: dict = field(default_factory=dict)
    """the join report of records whose scene is in no split of the run"""
    run: dict = field(default_factory=dict)
    """what the card says of the run itself (:func:`instrack.pack.card.run_record`)"""

    def __iter__(self):
        return iter(self.splits.items())

    def scenes_skipped(self) -> dict:
        return {s: why for st in self.splits.values() for s, why in st.skipped.items()}

    def as_json(self) -> dict:
        out = {sp: asdict(st) for sp, st in self.splits.items()}
        out[NOT_IN_RUN] = {"join": self.join_outside}
        out[RUN_KEY] = self.run
        return out

    @classmethod
    def from_json(cls, doc: dict) -> "RunStats":
        names = {f.name for f in fields(SplitStats)}
        splits = {sp: SplitStats(**{k: v for k, v in st.items() if k in names})
                  for sp, st in doc.items() if sp not in (NOT_IN_RUN, RUN_KEY)}
        return cls(splits, doc.get(NOT_IN_RUN, {}).get("join", {}), doc.get(RUN_KEY, {}))

    def write(self, path: Path) -> None:
        from ..units import write_json_atomic

        write_json_atomic(Path(path), self.as_json())

    @classmethod
    def read(cls, path: Path) -> "RunStats":
        from ..errors import DataError

        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except (OSError, ValueError, TypeError) as exc:
            raise DataError(f"run statistics unreadable ({exc})", path=path)

    @classmethod
    def of_dataset(cls, dataset) -> "RunStats":
        """The ``stats.json`` of a dataset directory or URL (:mod:`instrack.remote`)."""
        from ..errors import DataError
        from ..remote import as_location

        loc = as_location(dataset)
        if not loc.url:
            return cls.read(Path(dataset) / "stats.json")
        try:
            return cls.from_json(json.loads(loc.read_bytes("stats.json")))
        except (ValueError, TypeError) as exc:
            raise DataError(f"run statistics unreadable ({exc})", path=loc.join("stats.json"))
