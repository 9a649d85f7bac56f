"""``instrack bench run`` and ``instrack bench score``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..units import write_atomic, write_json_atomic


def _dataset_arg(value):
    from ..cli import dataset_arg as arg

    return arg(value)


def add_commands(sub) -> None:
    b = sub.add_parser("bench", help="the PIST benchmark: reference models and scoring")
    bs = b.add_subparsers(dest="bench_command", required=True)
    d = "(default: %(default)s)"
    r = bs.add_parser("run", help="run reference models, write predictions, score, report")
    r.add_argument("--model", default="copy,flow,lift",
                   help="comma-separated models: built in (copy, flow, lift, learned, and the "
                        "floors empty and reference-only) or any tracker as package.module:Name "
                        f"(instrack.bench.trackers) {d}")
    r.add_argument("--no-floors", action="store_true",
                   help="do not add the two floors (empty, reference-only: models that know "
                        "nothing, run first by default; they cost nothing)")
    r.add_argument("--dataset", type=_dataset_arg, required=True,
                   help="output root of instrack run, or its URL (http(s)://, s3://, ...)")
    r.add_argument("--split", default="val", help=f"split (val = nvs_sem_val) {d}")
    r.add_argument("--report", type=Path, required=True, help="report directory")
    r.add_argument("--shuffle", action="store_true",
                   help="feed each clip's frames in a random order (permutation study)")
    r.add_argument("--include-reference", action="store_true",
                   help="also score the prompted frame (by default it is not, as DAVIS and "
                        "SA-V skip it)")
    r.add_argument("--seed", type=int, default=0, help=f"seed of shuffling and noise {d}")
    r.add_argument("--workers", type=int, default=1,
                   help=f"processes the samples are spread over {d}")
    r.add_argument("--write-depth", action="store_true",
                   help="also write each model's depth PNGs (DIR/depth/; scored either way)")
    _add_model_options(r, d)
    r.add_argument("--samples", type=int, default=None, metavar="N",
                   help="only the split's first N samples (a smoke run; the report says so)")
    r.add_argument("--types", default=None, metavar="T,T",
                   help="only prompts of these types (text, point, box, mask)")
    r.set_defaults(func=cmd_run)
    _add_train(bs, d)
    s = bs.add_parser("score", help="score a predictions directory")
    s.add_argument("--dataset", type=_dataset_arg, required=True,
                   help="output root of instrack run, or its URL (http(s)://, s3://, ...)")
    s.add_argument("--split", default="val")
    s.add_argument("--predictions", type=Path, required=True)
    s.add_argument("--name", default=None, help="row name (default: the directory's name)")
    s.add_argument("--allow-missing", action="store_true",
                   help="score prompts without a prediction as 0 and say how many")
    s.add_argument("--include-reference", action="store_true",
                   help="also score the prompted frame (not by default)")
    s.add_argument("--report", type=Path, default=None, help="also write the tables here")
    s.add_argument("--workers", type=int, default=1,
                   help=f"processes the samples are spread over {d}")
    s.add_argument("--samples", type=int, default=None, metavar="N",
                   help="only the split's first N samples (as bench run --samples)")
    s.add_argument("--types", default=None, metavar="T,T",
                   help="only prompts of these types (as bench run --types)")
    s.add_argument("--per-prompt", type=Path, default=None, metavar="FILE",
                   help="also write every prompt's S-mIoU, S-SR and frame IoUs here (JSON)")
    s.set_defaults(func=cmd_score)


def _add_model_options(r, d: str) -> None:
    """bench run's options of the models that take any: weights, and SAM 2's settings."""
    r.add_argument("--checkpoint", type=Path, default=None,
                   help="the model's weights: learned (instrack bench train), sam2 (Meta's .pt)")
    r.add_argument("--sam2-config", default="sam2.1_hiera_t",
                   help=f"sam2: the package's config name (sam2.1_hiera_t/s/b+/l) {d}")
    r.add_argument("--random-weights", action="store_true",
                   help="sam2 without --checkpoint: random weights (checks the wiring only)")
    r.add_argument("--sam2-image-size", type=int, default=None,
                   help="sam2: the model's input size (default: the config's, 1024)")
    r.add_argument("--sam2-dtype", default="float32", choices=("float32", "bfloat16", "auto"),
                   help="sam2: its arithmetic; float32 on every host by default (masks that do "
                        "not depend on the CPU); bfloat16 (emulated, 5-16x slower, where the CPU "
                        "lacks it); auto: bfloat16 where the device has it natively (AVX512_BF16 "
                        f"or AMX, a bf16 GPU), else float32; recorded in run.json {d}")
    r.add_argument("--device", default="auto", help=f"sam2: cpu, cuda or auto {d}")


def _add_train(bs, d: str) -> None:
    from .learned import TrainConfig

    t = bs.add_parser("train", help="train the learned reference model on a split's shards")
    t.add_argument("--dataset", type=Path, required=True, help="output root of instrack run")
    t.add_argument("--split", default="train", help=f"split (train = nvs_sem_train) {d}")
    t.add_argument("--out", type=Path, required=True, help="checkpoint file to write")
    from ..options import add_dataclass_options

    add_dataclass_options(t.add_argument_group("training (TrainConfig)"), "train", TrainConfig)
    t.add_argument("--workers", type=int, default=0,
                   help=f"processes that make the training crops from the shards {d}")
    t.set_defaults(func=cmd_train)


def _write_report(results: dict, report: Path, title: str) -> None:
    from .report import report_chart, report_markdown

    report.mkdir(parents=True, exist_ok=True)
    write_json_atomic(report / "results.json", results)
    md = report_markdown(results, title)
    write_atomic(report / "results.md", md)
    report_chart(results, report / "results.png")
    print(md)
    print(f"report: {report / 'results.md'}, {report / 'results.json'}, {report / 'results.png'}")


def cmd_run(a) -> int:
    from ..data import resolve_split
    from ..progress import progress
    from .run import run_models
    from .trackers import model_name

    from .trackers import FLOORS

    specs = [m for m in a.model.split(",") if m]
    if not a.no_floors:
        specs = [f for f in FLOORS if f not in specs] + specs
    names = {model_name(m): m for m in specs}  # an unknown model is a DataError: exit 2
    if len(names) < len(specs):
        print(f"error: two models of {specs} go by one name", file=sys.stderr)
        return 2
    split = resolve_split(a.dataset, a.split)  # a DataError reaches main(): exit 2
    options = {"checkpoint": a.checkpoint, "sam2_config": a.sam2_config, "device": a.device,
               "random_weights": a.random_weights or None,
               "sam2_image_size": a.sam2_image_size, "sam2_dtype": a.sam2_dtype}
    bar = progress(total=None if a.samples or a.types else _prompt_count(a.dataset, split),
                   desc="+".join(names), unit="prompt")
    results = run_models({m: a.report / "predictions" / m for m in names}, a.dataset, split,
                         shuffle=a.shuffle, seed=a.seed, workers=a.workers,
                         include_reference=a.include_reference, progress=bar.update,
                         write_depth=a.write_depth, specs=names,
                         options={k: str(v) for k, v in options.items() if v is not None},
                         samples=a.samples, types=_types(a.types))
    bar.close()
    _write_report(results, a.report, f"PIST, split {split}" + (" (shuffled)" if a.shuffle else "")
                  + (f" (first {a.samples} samples only)" if a.samples else ""))
    return 0


def _types(spec: str | None) -> tuple | None:
    from ..errors import DataError

    if not spec:
        return None
    types = tuple(t for t in spec.split(",") if t)
    bad = [t for t in types if t not in ("text", "point", "box", "mask")]
    if bad:
        raise DataError(f"unknown prompt types {bad} (text, point, box, mask)")
    return types


def _prompt_count(dataset: Path, split: str) -> int | None:
    """The split's prompts from the run's stats.json (the progress bar's total; reading every
    shard to count them would read the split twice), None when it is not there."""
    from ..errors import DataError
    from ..pack.stats import RunStats

    from ..remote import as_location

    loc = as_location(dataset)
    if not loc.url:
        path = Path(dataset) / "stats.json"
        if not path.is_file():
            return None
        try:
            return RunStats.read(path).splits[split].prompts
        except (DataError, KeyError):
            return None
    try:
        import json

        return RunStats.from_json(json.loads(loc.read_bytes("stats.json"))).splits[split].prompts
    except (DataError, KeyError, ValueError, TypeError):
        return None


def cmd_train(a) -> int:
    from .learned import TrainConfig
    from .learned_train import train

    from ..options import dataclass_overrides

    cfg = TrainConfig(**dataclass_overrides(a, "train"))
    r = train(a.dataset, a.split, a.out, cfg, a.workers)
    print(f"trained {r['parameters']} parameters on {len(r['scenes'])} scenes: "
          f"{r['crops']['ref']} reference-step and {r['crops']['track']} tracking-step crops "
          f"(made in {r['data_seconds']:.0f} s), {r['steps']} steps in {r['seconds']:.0f} s")
    for i, name in enumerate(("reference step", "tracking step")):
        line = f"{name}: loss {r['first_loss'][i]:.3f} -> {r['last_loss'][i]:.3f}"
        if r["eval_before"][i] is not None:
            line += (f"; over {cfg.eval_crops} fixed training crops {r['eval_before'][i]:.3f} "
                     f"before training, {r['eval_after'][i]:.3f} after")
        print(line)
    v = r["validation"]
    if v["overall_s_miou"]:
        print(f"validation curve ({v['prompts']} prompts of {v['split']}, Overall S-mIoU per "
              f"epoch): {', '.join(f'{x:.1f}' for x in v['overall_s_miou'])} "
              f"(lift {v['lift']:.1f})")
    print(f"checkpoint: {a.out}; loss and validation curves: {a.out.with_suffix('.loss.png')}")
    return 0


def cmd_score(a) -> int:
    from .run import score

    r = score(a.dataset, a.split, a.predictions, a.include_reference, a.allow_missing,
              a.workers, samples=a.samples, types=_types(a.types), per_prompt=a.per_prompt)
    if r["missing"]:
        print(f"{r['missing']} prompts had no prediction and scored 0", file=sys.stderr)
    name = a.name or a.predictions.name
    if a.report:
        _write_report({name: r}, a.report, f"PIST, split {r['split']}")
    else:
        print(json.dumps({name: r}, indent=1, sort_keys=True))
    return 0
