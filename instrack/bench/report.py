"""The benchmark's report: the Markdown table (with the paper's figures beside ours) and the
chart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import docs_ref

#: the G2TAM paper's Table 1 (S-mIoU / S-SR, %) and depth (Abs Rel %, delta < 1.03 %),
#: measured on real ScanNet++, for reference beside ours
PAPER_ROWS = {
    "SAM2 (paper)": {"visual": (47.6, 53.1)},
    "Cutie-base (paper)": {"visual": (42.7, 51.9)},
    "ReferDINO (paper)": {"text": (41.7, 48.2)},
    "ReferFormer (paper)": {"text": (37.6, 43.7)},
    "Pi3 (paper)": {"depth": (2.54, 86.72)},
    "G2TAM (paper)": {"overall": (74.3, 80.1), "depth": (2.51, 86.91)},
}


def fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def _cell(r: dict, g: str) -> str:
    """``S-mIoU [lo, hi] / S-SR [lo, hi]`` of one group, or -."""
    x = r[g]
    if x["s_miou"] is None:
        return "-"
    ci = (r.get("intervals") or {}).get(g)
    if not ci:
        return f"{fmt(x['s_miou'])} / {fmt(x['s_sr'])}"
    return (f"{fmt(x['s_miou'])} [{fmt(ci['s_miou'][0])}, {fmt(ci['s_miou'][1])}] / "
            f"{fmt(x['s_sr'])} [{fmt(ci['s_sr'][0])}, {fmt(ci['s_sr'][1])}]")


def report_markdown(results: dict, title: str) -> str:
    groups = ("text", "visual", "overall", "point", "box", "mask")
    include = any(r.get("include_reference") for r in results.values())
    lines = [f"# {title}", "",
             "The headline: S-mIoU / S-SR over the frames where the prompt's target is present "
             "(at least the frame's visibility threshold), the reference frame "
             + ("included (--include-reference)" if include else "not scored") +
             "; frames with a sliver of the target are ignored. `empty` and `reference-only` "
             "are the floors: models that know nothing. The rules: "
             f"`{docs_ref('benchmark', 'the-headline-measures-tracking-not-absence')}` in "
             "instrack's documentation.", "",
             "| model | " + " | ".join(f"{g.capitalize()} S-mIoU / S-SR" for g in groups) +
             " | Abs Rel | delta<1.03 | prompts (T/P/B/M) | scenes |",
             "|---|" + "---|" * (len(groups) + 4)]
    for name, r in results.items():
        lines.append(
            f"| {name} | " + " | ".join(_cell(r, g) for g in groups) +
            f" | {fmt(r['depth']['abs_rel'], 2)} | {fmt(r['depth']['delta_1_03'], 2)} | "
            f"{r['text']['n']}/{r['point']['n']}/{r['box']['n']}/{r['mask']['n']} | "
            f"{r.get('scenes', '-')} |")
    lines += beside_lines(results)
    lines += ["", "Published rows, measured on REAL ScanNet++ by the G2TAM paper (not comparable "
              "to a synthetic split):", "",
              "| model | Text | Visual | Overall | depth (Abs Rel / delta<1.03) |",
              "|---|---|---|---|---|"]
    for name, r in PAPER_ROWS.items():
        cell = {k: " / ".join(str(v) for v in r[k]) if k in r else "-"
                for k in ("text", "visual", "overall", "depth")}
        lines.append(f"| {name} | {cell['text']} | {cell['visual']} | {cell['overall']} | "
                     f"{cell['depth']} |")
    lines += ["", "S-mIoU / S-SR in percent over prompts, [95% bootstrap interval over scenes]; "
              "Visual = point + box prompts; Overall = text + point + box (means over prompts: "
              "weighted by prompt count, as the paper's); Point, Box and Mask alone. Text rows "
              "of the reference models use oracle grounding of the reference view. With one "
              "scene the interval has zero width: there is nothing to resample."]
    lines += reference_table(results)
    lines += checkpoint_lines(results)
    lines += spread_table(results)
    sources = next((r.get("sensor_depth") for r in results.values() if r.get("sensor_depth")),
                   None)
    if sources:
        lines += ["", "Sensor depth the models saw (samples): " + ", ".join(
            f"{k} {v}" for k, v in sources.items()) + " (lidar: the shards' fNNN.lidar.png; "
            "+faults: simulated faults added when the shards were packed; simulated: the "
            "shards carry no sensor depth, a stand-in from the rendered depth)."]
    return "\n".join(lines) + "\n"


def beside_lines(results: dict) -> list[str]:
    """The figures reported beside the headline (absence, the looser S-SR, the earlier
    all-frames rule) and the split's (prompt, frame) pairs by kind."""
    lines = []
    lines += ["", "Beside the headline, never folded into it: the false-positive rate on "
              "frames where the target is absent (share of them with a predicted target, %); "
              "the share of prompts whose S-mIoU > 0.5 (a looser reading of S-SR, %); the "
              "all-frames figure under the earlier rule (every frame, the reference too, an "
              "absent target with an empty prediction scoring 1), so older numbers compare:", "",
              "| model | false positives on absent frames (T / V / O) | S-mIoU > 0.5 "
              "(T / V / O) | all frames, earlier rule: O S-mIoU / S-SR |", "|---|---|---|---|"]
    for name, r in results.items():
        fp = " / ".join(fmt(r[g].get("false_positive_rate")) for g in ("text", "visual",
                                                                        "overall"))
        sr = " / ".join(fmt(r[g].get("sr_miou50")) for g in ("text", "visual", "overall"))
        af = r["overall"].get("all_frames") or {}
        lines.append(f"| {name} | {fp} | {sr} | {fmt(af.get('s_miou'))} / "
                     f"{fmt(af.get('s_sr'))} |")
    o = next(iter(results.values()))["overall"] if results else {}
    frames = (o.get("present_frames") or 0) + (o.get("absent_frames") or 0) + (
        o.get("sliver_frames") or 0)
    if frames:
        lines += ["", f"Scored (prompt, frame) pairs of the Overall group: {frames}: target "
                  f"present {o['present_frames']}, absent {o['absent_frames']} "
                  f"({100 * o['absent_frames'] / frames:.1f}%: the absent share), a sliver "
                  f"{o['sliver_frames']} (ignored); prompts without a present frame left: "
                  f"{o.get('unscored', 0)} (not in the headline)."]
    return lines


def reference_table(results: dict) -> list[str]:
    """Markdown lines: each model's reference-frame IoU per prompt type (how well it turned
    the prompt into the object: GrabCut for the weight-free models' clicks and boxes)."""
    rows = [(name, r["reference_iou"]) for name, r in results.items()
            if r.get("reference_iou") and name not in ("empty", "reference-only")]
    if not rows:
        return []
    types = ("text", "point", "box", "mask")
    out = ["", "Reference-frame IoU (%) per prompt type: the mask each model starts from on the "
           "prompted frame against the ground truth there (copy, flow and lift start from "
           "GrabCut for points and boxes, the mask itself for mask prompts, the oracle view "
           "for text; learned from its own reference step):", "",
           "| model | " + " | ".join(types) + " |", "|---|" + "---|" * len(types)]
    for name, ref in rows:
        out.append(f"| {name} | " + " | ".join(
            f"{fmt(ref[t]['iou'])} ({ref[t]['n']})" if ref[t]["n"] else "-" for t in types)
            + " |")
    return out


def checkpoint_lines(results: dict) -> list[str]:
    """The checkpoints the trained models' rows come from, and what they were trained on."""
    out = []
    for name, r in results.items():
        rec = r.get("model_record") or {}
        if "sam2_dtype" in rec:
            out += ["", f"`{name}`: precision {rec['sam2_dtype']} (--sam2-dtype "
                    f"{rec.get('sam2_dtype_requested', rec['sam2_dtype'])}), config "
                    f"{rec.get('sam2_config')}, "
                    + ("random weights" if rec.get("random_weights") else
                       f"checkpoint sha256 {str(rec.get('checkpoint_sha256'))[:16]}") + "."]
        if "checkpoint" in rec:
            t = rec.get("trained_on") or {}
            scenes = t.get("scenes") or []
            out += ["", f"`{name}`: checkpoint `{rec['checkpoint']}` (sha256 "
                    f"{rec.get('checkpoint_sha256', '?')[:16]}), trained on split "
                    f"{t.get('split', '?')} ({len(scenes)} scenes: "
                    f"{', '.join(scenes[:12])}{' ...' if len(scenes) > 12 else ''}; manifest "
                    f"sha256 {str(t.get('manifest_sha256', '?'))[:16]}), none of them in this "
                    "split (bench run refuses a split that shares one)."]
    return out


def spread_table(results: dict) -> list[str]:
    """Markdown lines: each model's S-mIoU by spread bucket (degrees between the reference
    view and a frame), per group, with the bucket's share of the frames' weight."""
    from .metrics import SPREAD_BUCKETS

    rows = [(name, g, r["by_spread"][g]) for name, r in results.items()
            for g in ("text", "visual", "overall") if g in (r.get("by_spread") or {})]
    if not rows:
        return []
    names = [b for b, _, _ in SPREAD_BUCKETS]
    out = ["", "S-mIoU by the angle between the reference view and a frame, over the frames "
           "where the target is present (degrees; a frame "
           "weighs 1 / its prompt's frame count, as in S-mIoU; share: of that weight; "
           "sum(share x S-mIoU) = the group's S-mIoU):", "",
           "| model | group | " + " | ".join(f"{b} S-mIoU (share)" for b in names) + " |",
           "|---|---|" + "---|" * len(names)]
    for name, g, by in rows:
        out.append(f"| {name} | {g} | " + " | ".join(
            f"{fmt(by[b]['s_miou'])} ({by[b]['share']:.2f})" for b in names) + " |")
    return out


def report_chart(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = ["text", "visual", "overall", "mask"]
    fig, ax = plt.subplots(figsize=(7, 3.2), dpi=110)
    width = 0.8 / max(1, len(results))
    for i, (name, r) in enumerate(results.items()):
        vals = [r[g]["s_miou"] or 0 for g in groups]
        ax.bar(np.arange(len(groups)) + i * width, vals, width, label=name)
    ax.set_xticks(np.arange(len(groups)) + width * (len(results) - 1) / 2)
    ax.set_xticklabels([g.capitalize() for g in groups])
    ax.set_ylabel("S-mIoU (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.set_title("PIST on the synthetic validation split")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
