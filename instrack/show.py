"""Look at what was made: contact sheets per sample or prompt, and statistics plots.

A sheet shows the clip's frames in a grid: the target's ground-truth mask overlaid in colour,
the reference frame outlined, its 5 clicks, centre point and box drawn on it, the prompt (text
and source) as the caption, and the frame id and visible pixels under each frame. With
predictions, each frame shows ground truth and prediction side by side with the frame IoU.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .draw import overlay, put_text
from .units import write_atomic

GT_COLOUR = (40, 220, 60)      # RGB
PRED_COLOUR = (230, 60, 200)
REF_COLOUR = (255, 200, 0)


@dataclass(frozen=True)
class Tile:
    """Where frame ``index`` sits in a sheet: top-left (x, y), scale from frame pixels."""

    index: int
    x: int
    y: int
    scale: float
    kind: str  # "gt" or "pred"


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > width and cur:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return lines + ([cur] if cur else [])


def render_sheet(item, predictions: list | None = None, cols: int = 6,
                 tile_width: int = 240) -> tuple[np.ndarray, list[Tile]]:
    """(sheet (H, W, 3) uint8 RGB, tiles) for one prompt item."""
    import cv2

    from .masks import iou

    s, p = item.sample, item.prompt
    n = s.n_frames
    h0, w0 = s.rgb[0].shape[:2]
    scale = tile_width / w0
    th = int(round(h0 * scale))
    per = 2 if predictions is not None else 1
    cols = max(1, min(cols, n)) if per == 1 else max(1, min(cols // 2 or 1, n))
    rows = (n + cols - 1) // cols
    cap_lines = [f"{p['prompt_id']}  [{p['type']}]  objects {p['object_ids']}"]
    sp = s.meta.get("spread")
    if sp:
        own = [sp["objects"].get(str(t)) for t in p["object_ids"]]
        cap_lines.append(f"spread: views {sp['view_angle_deg']:.0f} deg apart at most, cameras "
                         f"{sp['baseline_m']:.2f} m; the object's views "
                         f"{max((x for x in own if x is not None), default=0):.0f} deg")
    if p.get("text"):
        cap_lines += _wrap(f"\"{p['text']}\" ({p.get('source')}, {p.get('category')})",
                           int(tile_width * cols * per / 7))
    cap_h = 18 * len(cap_lines) + 8
    foot = 30
    sheet = np.full((cap_h + rows * (th + foot), cols * per * tile_width, 3), 24, np.uint8)
    for k, line in enumerate(cap_lines):
        put_text(sheet, line, (6, 16 + 18 * k), 0.45)
    obj = {o["object_id"]: o for o in s.meta["objects"]}
    vis = [sum(obj[t]["visible_px"][i] for t in p["object_ids"] if t in obj) for i in range(n)]
    from .geometry import view_angles, view_geometry

    dirs, _ = view_geometry(s.meta["frames"])
    ang = view_angles(dirs, dirs[p["ref_frame"]])
    kinds = scored_frames(s.meta["frames"], vis, p["ref_frame"])
    tiles = []
    for i in range(n):
        r, c = divmod(i, cols)
        y = cap_h + r * (th + foot)
        for j in range(per):
            x = (c * per + j) * tile_width
            if j == 0:
                img = overlay(s.rgb[i], item.gt_masks[i], GT_COLOUR)
            else:
                img = overlay(s.rgb[i], predictions[i], PRED_COLOUR)
            big = cv2.resize(img, (tile_width, th), interpolation=cv2.INTER_NEAREST)
            if i == p["ref_frame"] and j == 0:
                _draw_prompt(big, p, scale)
                cv2.rectangle(big, (1, 1), (tile_width - 2, th - 2), REF_COLOUR, 3)
            sheet[y:y + th, x:x + tile_width] = big
            tiles.append(Tile(i, x, y, scale, "gt" if j == 0 else "pred"))
            fid = s.meta['frames'][i]['frame_id'].removeprefix("frame_")
            label = (f"{fid} {vis[i]}px {ang[i]:.0f}deg {kinds[i]}" if j == 0 else
                     f"pred IoU {iou(predictions[i], item.gt_masks[i]):.2f}")
            put_text(sheet, label, (x + 4, y + th + 18), 0.4)
    return sheet, tiles


def scored_frames(frames: list, target_px: list, ref: int) -> list[str]:
    """Per frame, how the benchmark scores it (a sheet's caption): scored, absent, a sliver
    (ignored) or the reference frame (not scored)."""
    from .bench.metrics import frame_kind

    short = {"present": "scored", "absent": "absent", "sliver": "sliver: ignored",
             "reference": "ref"}
    return [short[frame_kind(i, target_px[i], fr.get("visible_min_px", 1), ref)]
            for i, fr in enumerate(frames)]


def _draw_prompt(img, p, scale):
    import cv2

    if "box" in p:
        x0, y0, x1, y1 = p["box"]
        cv2.rectangle(img, (int(x0 * scale), int(y0 * scale)),
                      (int((x1 + 1) * scale) - 1, int((y1 + 1) * scale) - 1), (255, 60, 60), 2)
    for x, y in p.get("points", []):
        cv2.circle(img, (int(x * scale), int(y * scale)), 4, (255, 255, 255), -1)
        cv2.circle(img, (int(x * scale), int(y * scale)), 4, (0, 0, 0), 1)
    if "centre_point" in p:
        x, y = p["centre_point"]
        cv2.drawMarker(img, (int(x * scale), int(y * scale)), (255, 40, 40), cv2.MARKER_CROSS,
                       12, 2)


def write_sheet(path: Path, sheet: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet[:, :, ::-1])


def _dataset_arg(value):
    from .cli import dataset_arg

    return dataset_arg(value)


def select_items(dataset: Path, split: str, sample: str | None = None,
                 prompt: str | None = None, random_n: int | None = None, seed: int = 0):
    from .data import InsTrack

    items = []
    for it in InsTrack(dataset, split).prompts():
        if prompt and it.prompt["prompt_id"] != prompt:
            continue
        if sample and it.sample.key != sample:
            continue
        items.append(it)
    if random_n:
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(items), size=min(random_n, len(items)), replace=False)
        items = [items[k] for k in sorted(pick)]
    return items


def add_commands(sub) -> None:
    d = "(default: %(default)s)"
    s = sub.add_parser("show", help="contact sheets of samples/prompts, or statistics plots")
    s.add_argument("--dataset", type=_dataset_arg, required=True,
                   help="output root of instrack run, or its URL (http(s)://, s3://, ...)")
    s.add_argument("--split", default="val", help=f"split (val = nvs_sem_val) {d}")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--sample", default=None, help="one sample key: a sheet per prompt of it")
    g.add_argument("--prompt", default=None, help="one prompt id")
    g.add_argument("--random", type=int, default=None, metavar="N", help="N random prompts")
    g.add_argument("--stats", action="store_true", help="statistics plots of the whole dataset")
    g.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                   help="one scene (--scene) in 3D for the Rerun viewer: the mesh by instance, "
                        "each kept frame's camera, image, instance map, depth and prompts")
    s.add_argument("--scene", default=None, help="--rerun: the scene id")
    s.add_argument("--scannetpp", type=Path, default=None, metavar="ROOT",
                   help="--rerun: the ScanNet++ root the run read (the mesh is there)")
    s.add_argument("--rerun-side", type=int, default=480,
                   help=f"--rerun: longer side of the logged images, pixels {d}")
    s.add_argument("--predictions", type=Path, default=None,
                   help="a predictions directory: draw them beside the ground truth")
    s.add_argument("--out", type=Path, default=None, help="where the PNGs go")
    s.add_argument("--seed", type=int, default=0, help=f"seed of --random {d}")
    s.set_defaults(func=cmd_show)


def cmd_show(a) -> int:
    from .bench.predictions import load_prediction
    from .data import resolve_split

    if a.rerun:
        return _cmd_rerun(a)
    if a.out is None:
        print("error: --out is needed (where the PNGs go)", file=sys.stderr)
        return 2
    if a.stats:
        from .pack.plots import dataset_plots

        plots = dataset_plots(a.dataset, a.out)  # from stats.json: no shard read
        card = Path(a.dataset) / "README.md"
        if not isinstance(a.dataset, str) and card.is_file() and \
                a.out.resolve().is_relative_to(a.dataset.resolve()):
            link_plots_in_card(card, [p.resolve() for p in plots])
        for p in plots:
            print(p)
        return 0
    split = resolve_split(a.dataset, a.split)  # a DataError reaches main(): exit 2
    items = select_items(a.dataset, split, a.sample, a.prompt,
                         a.random if a.random else (None if (a.sample or a.prompt) else 3),
                         a.seed)
    if not items:
        print("error: nothing matched", file=sys.stderr)
        return 2
    for it in items:
        preds = load_prediction(a.predictions, it) if a.predictions else None
        sheet, _ = render_sheet(it, preds)
        p = a.out / f"{it.prompt['prompt_id']}.png"
        write_sheet(p, sheet)
        print(p)
    return 0


def _cmd_rerun(a) -> int:
    from .browse.recording import write_recording
    from .progress import progress

    if not a.scene or not a.scannetpp:
        print("error: --rerun needs --scene ID and --scannetpp ROOT (the mesh is read from the "
              "ScanNet++ root)", file=sys.stderr)
        return 2
    bar = progress(desc="rerun", unit="frame")
    try:
        r = write_recording(a.dataset, a.scene, a.rerun, a.scannetpp, a.rerun_side,
                            progress=bar.update)
    finally:
        bar.close()
    print(f"{a.rerun}: scene {a.scene}, {r['frames']} kept frames, {r['objects']} objects, "
          f"{r['prompts']} prompts (open it with: rerun {a.rerun})")
    return 0


def link_plots_in_card(card: Path, plots: list[Path], title: str = "Plots") -> None:
    """Append (once) links to the plots to a dataset card, under ``## <title>``."""
    text = card.read_text()
    if f"## {title}\n" in text:
        return
    base = card.parent.resolve()
    rel = [p.resolve().relative_to(base) if p.resolve().is_relative_to(base) else p
           for p in plots]
    text += f"\n## {title}\n\n" + "\n".join(f"![{p.stem}]({p})" for p in rel) + "\n"
    write_atomic(card, text)
