"""The site's statistics page: the dataset card and the statistics plots, both rendered from the
run's typed statistics (``stats.json``)."""

from __future__ import annotations

from pathlib import Path

from ..units import write_atomic


def write_stats_page(dataset: Path, site: Path) -> Path:
    """SITE/stats.html and SITE/stats/*.png (``instrack show --stats``'s plots)."""
    from ..pack.card import card_doc
    from ..pack.plots import stats_plots
    from ..pack.stats import RunStats

    stats = RunStats.of_dataset(dataset)  # read once; no shard opened
    body = card_doc(stats).html()  # the card's blocks as HTML (its Markdown is not read)
    plots = stats_plots(stats, site / "stats")
    figs = "".join(f"<figure><img src='stats/{p.name}' alt='{p.stem}'>"
                   f"<figcaption>{p.stem}</figcaption></figure>" for p in plots)
    page = (_HEAD.format(title="InsTrack statistics") +
            "<nav><a href='index.html'>samples</a> | <b>statistics</b></nav>"
            f"<h1>Statistics</h1><section class='plots'>{figs}</section>"
            f"<section class='card'>{body}</section></body></html>\n")
    path = site / "stats.html"
    write_atomic(path, page.encode())
    return path


_HEAD = ("<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{title}</title>"
         "<link rel='icon' href='data:,'><link rel='stylesheet' href='assets/style.css'>"
         "</head><body>")
