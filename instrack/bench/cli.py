"""``instrack bench run`` and ``instrack bench score``."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_commands(sub) -> None:
    b = sub.add_parser("bench", help="the PIST benchmark: reference models and scoring")
    bs = b.add_subparsers(dest="bench_command", required=True)
    d = "(default: %(default)s)"
    r = bs.add_parser("run", help="run reference models, write predictions, score, report")
    r.add_argument("--model", default="copy,flow,lift",
                   help=f"comma-separated models (copy, flow, lift) {d}")
    r.add_argument("--dataset", type=Path, required=True, help="output root of instrack run")
    r.add_argument("--split", default="val", help=f"split (val = nvs_sem_val) {d}")
    r.add_argument("--report", type=Path, required=True, help="report directory")
    r.add_argument("--scannetpp", type=Path, default=None,
                   help="dataset root, for the real iPhone sensor depth (default: simulated)")
    r.add_argument("--shuffle", action="store_true",
                   help="feed each clip's frames in a random order (permutation study)")
    r.add_argument("--exclude-reference", action="store_true",
                   help="do not score the prompted frame (semi-supervised protocol)")
    r.add_argument("--seed", type=int, default=0, help=f"seed of shuffling and noise {d}")
    r.add_argument("--workers", type=int, default=1,
                   help=f"processes the samples are spread over {d}")
    r.set_defaults(func=cmd_run)
    s = bs.add_parser("score", help="score a predictions directory")
    s.add_argument("--dataset", type=Path, required=True)
    s.add_argument("--split", default="val")
    s.add_argument("--predictions", type=Path, required=True)
    s.add_argument("--name", default=None, help="row name (default: the directory's name)")
    s.add_argument("--allow-missing", action="store_true",
                   help="score prompts without a prediction as 0 and say how many")
    s.add_argument("--exclude-reference", action="store_true")
    s.add_argument("--report", type=Path, default=None, help="also write the tables here")
    s.add_argument("--workers", type=int, default=1,
                   help=f"processes the samples are spread over {d}")
    s.set_defaults(func=cmd_score)


def _write_report(results: dict, report: Path, title: str) -> None:
    from .run import report_chart, report_markdown

    report.mkdir(parents=True, exist_ok=True)
    (report / "results.json").write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    md = report_markdown(results, title)
    (report / "results.md").write_text(md)
    report_chart(results, report / "results.png")
    print(md)
    print(f"report: {report / 'results.md'}, {report / 'results.json'}, {report / 'results.png'}")


def cmd_run(a) -> int:
    from tqdm import tqdm

    from ..data import InsTrack
    from .models import MODELS
    from .run import resolve_split, run_models

    models = [m for m in a.model.split(",") if m]
    bad = [m for m in models if m not in MODELS]
    if bad:
        print(f"error: unknown models {bad} (known: {list(MODELS)})", file=sys.stderr)
        return 2
    split = resolve_split(a.dataset, a.split)  # a DataError reaches main(): exit 2
    n = sum(len(s.meta["prompts"]) for s in InsTrack(a.dataset, split).samples())
    bar = tqdm(total=n, desc="+".join(models), unit="prompt", file=sys.stderr, leave=False)
    results = run_models({m: a.report / "predictions" / m for m in models}, a.dataset, split,
                         a.scannetpp, a.shuffle, a.seed, a.workers, a.exclude_reference,
                         progress=bar.update)
    bar.close()
    _write_report(results, a.report, f"PIST, split {split}" + (" (shuffled)" if a.shuffle else ""))
    return 0


def cmd_score(a) -> int:
    from .run import score

    r = score(a.dataset, a.split, a.predictions, a.exclude_reference, a.allow_missing,
              a.workers)
    if r["missing"]:
        print(f"{r['missing']} prompts had no prediction and scored 0", file=sys.stderr)
    name = a.name or a.predictions.name
    if a.report:
        _write_report({name: r}, a.report, f"PIST, split {r['split']}")
    else:
        print(json.dumps({name: r}, indent=1, sort_keys=True))
    return 0
