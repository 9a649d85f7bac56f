"""The documentation: the README's shape, the site built with ``--strict`` and opened in headless
Chromium, the API reference, every recipe run by a test, the documentation the code cites, and
no passage stated on two pages."""

from __future__ import annotations

import ast
import functools
import http.server
import json
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from recipes import PAGES, REPO, all_recipes, run_bash, run_python

DOCS = REPO / "docs"


def _words(text: str) -> list[str]:
    """The prose of a page: code blocks and link targets left out, lower case."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"\]\([^)]*\)", "]", text)
    return re.findall(r"[a-z0-9][a-z0-9'.\-_/]*", text.lower())


def _slug(heading: str) -> str:
    """Python-Markdown's toc slug (what mkdocs and GitHub make of a heading, for our headings)."""
    s = re.sub(r"[`*]", "", heading).strip().lower()
    s = re.sub(r"[^\w\s-]", "", s)
    return re.sub(r"[-\s]+", "-", s).strip("-")


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {_slug(h) for h in re.findall(r"^#+ (.+)$", text, re.M)}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--quiet", "-d",
                        str(out)], cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"})
    assert p.returncode == 0, p.stderr
    return out


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def served(site):
    srv = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(_Quiet, directory=str(site)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()


def test_the_readme_is_short_and_starts_with_the_two_commands():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= 200, len(lines)
    block = lines[lines.index("```") + 1:]
    assert block[0].startswith("make demo ") and block[1].startswith("make test ")
    assert lines.index("```") < 4


def test_the_site_builds_strictly_with_a_page_per_topic_and_the_api(site):
    pages = sorted(p.relative_to(site).as_posix() for p in site.glob("*.html")
                   if p.name != "404.html")
    assert len(pages) >= 8, pages
    assert {p.stem for p in DOCS.glob("*.md")} == {Path(p).stem for p in pages}
    api = (site / "api.html").read_text()
    for ident in ("instrack.data.InsTrack", "instrack.bench.trackers.Tracker.predict_rles",
                  "instrack.stages.prompts.PromptsConfig", "instrack.scannetpp.ScannetppSource"):
        assert f'id="{ident}"' in api, ident
    # a docstring's text is there, not only the name
    assert "round-robin" in api and "COCO RLEs per frame" in api


def test_a_broken_link_fails_the_strict_build(tmp_path):
    """--strict is what keeps the links true: a copy with one dead anchor does not build."""
    copy = tmp_path / "repo"
    shutil.copytree(DOCS, copy / "docs")
    shutil.copy(REPO / "mkdocs.yml", copy)
    page = copy / "docs" / "index.md"
    page.write_text(page.read_text() + "\nSee [nowhere](benchmark.md#no-such-section).\n")
    cfg = (copy / "mkdocs.yml").read_text().replace("paths: [.]", f"paths: [{REPO}]")
    (copy / "mkdocs.yml").write_text(cfg)
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d",
                        str(tmp_path / "out")], cwd=copy, capture_output=True, text=True,
                       timeout=300, env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin"})
    assert p.returncode != 0 and "no-such-section" in p.stderr


def test_the_index_and_the_benchmark_page_render_with_navigation(served):
    from browser import Browser

    b = Browser()
    try:
        for page, needle in (("index.html", "Where to read"),
                             ("benchmark.html", "The headline measures tracking")):
            b.get(f"{served}/{page}")
            b.wait_for("document.querySelectorAll('nav.md-nav--primary a').length > 0")
            d = b.driver
            links = d.execute_script("return Array.from(document.querySelectorAll("
                                     "'nav.md-nav--primary a.md-nav__link')).map(a => a.href);")
            assert len({u.split("#")[0] for u in links if u.endswith(".html")}) >= 8, links
            assert needle in d.find_element("css selector", "article").text
            assert d.find_elements("css selector", "article table")  # tables rendered
            assert b.errors() == [], page
    finally:
        b.quit()


RUNNERS = {"recipe", "run_python", "run_bash", "_recipe", "_run"}


def _recipes_run_by_tests() -> set[str]:
    """The names tests hand to the recipe runners: the first argument of a call to one of
    RUNNERS, or a value of a ``parametrize("name", [...])`` whose test passes ``name`` to one."""
    found = set()
    for path in (REPO / "tests").glob("test_*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.Call):
                continue
            fn = getattr(node.func, "id", getattr(node.func, "attr", ""))
            if fn in RUNNERS and node.args and isinstance(node.args[0], ast.Constant):
                found.add(node.args[0].value)
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, ast.FunctionDef):
                continue
            passes = any(isinstance(c, ast.Call) and getattr(c.func, "id", "") in RUNNERS
                         and c.args and getattr(c.args[0], "id", "") == "name"
                         for c in ast.walk(fn))
            for dec in fn.decorator_list:
                if (passes and isinstance(dec, ast.Call) and dec.args
                        and getattr(dec.args[0], "value", "") == "name"):
                    found |= {e.value for e in dec.args[1].elts if isinstance(e, ast.Constant)}
    return found


def test_every_recipe_is_run_by_a_test():
    """Each recipe of the documentation is handed by a test to tests/recipes.py's runners
    (which fail on a name no page has); and the ones the docs promise are there."""
    names = set(all_recipes())
    assert {"install", "download", "loading", "score", "tracker", "tracker-sample",
            "new-stage"} <= names, names
    run = _recipes_run_by_tests()
    assert names <= run, sorted(names - run)
    assert run <= names, sorted(run - names)


def test_the_readmes_links_resolve():
    text = (REPO / "README.md").read_text()
    for target in re.findall(r"\]\(([^)]+)\)", text):
        if target.startswith("http"):
            continue
        path, _, anchor = target.partition("#")
        assert (REPO / path).exists(), target
        if anchor:
            assert anchor in _anchors(REPO / path), target


def test_the_documentation_the_code_cites_exists():
    """Every docs_ref(page, anchor) in the package names a page and a heading that exist."""
    cited = []
    for py in (REPO / "instrack").rglob("*.py"):
        for node in ast.walk(ast.parse(py.read_text())):
            if (isinstance(node, ast.Call) and getattr(node.func, "id", "") == "docs_ref"
                    and all(isinstance(a, ast.Constant) for a in node.args)):
                cited.append((py.name, *[a.value for a in node.args]))
    assert len(cited) >= 4, cited
    for where, page, *anchor in cited:
        assert (DOCS / f"{page}.md").is_file(), (where, page)
        if anchor:
            assert anchor[0] in _anchors(DOCS / f"{page}.md"), (where, page, anchor)


def test_the_readme_copies_the_sites_text_word_for_word():
    """The README's description and the demo's benchmark table are the site's, verbatim."""
    readme = (REPO / "README.md").read_text()
    para = readme[readme.index("instrack regenerates"):]
    para = para[:para.index("\n\n")]
    assert para in (DOCS / "index.md").read_text()
    bench = (DOCS / "benchmark.md").read_text()
    table = bench[bench.index("| model | Text S-mIoU / S-SR"):]
    table = table[:table.index("\n\n")]
    assert table in readme


def test_no_passage_is_on_two_pages():
    """No run of 10 words of prose is on two pages of the site (the README may copy the site:
    above). Catches a fact pasted twice; facts restated in other words were checked by hand."""
    where: dict[str, set] = {}
    for page in PAGES:
        if page.name == "README.md":
            continue
        w = _words(page.read_text())
        for i in range(len(w) - 9):
            where.setdefault(" ".join(w[i:i + 10]), set()).add(page.name)
    twice = {k: sorted(v) for k, v in where.items() if len(v) > 1}
    assert not twice, list(twice.items())[:5]


def test_help_ends_with_a_pointer_to_the_docs():
    p = subprocess.run([str(Path(sys.executable).parent / "instrack"), "--help"],
                       capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0
    last = p.stdout.strip().splitlines()[-1]
    assert "docs/index.md" in last and "make docs" in last


def test_the_loading_recipe(pipeline_out):
    ns = run_python("loading", {"OUT": pipeline_out, "SPLIT": "train"})
    batch = ns["batch"]
    assert batch["rgb"].ndim == 4 and batch["gt_masks"].shape == batch["rgb"].shape[:3]
    assert ns["ds"].split == "nvs_sem_train" and ns["item"].sample.key


def test_the_train_shapes_recipe(pipeline_out):
    """8 frames at 512 px (the tiny fixture's frames are smaller: 512 enlarges them; its
    clips have at least 8 frames) through 2 DataLoader workers, two epochs trained."""
    ns = run_python("train-shapes", {"OUT": pipeline_out, "SPLIT": "train"})
    batch = ns["batch"]
    k, h, w, _ = batch["rgb"].shape
    assert max(h, w) == 512 and k <= 8 and batch["gt_masks"].shape == (k, h, w)
    assert batch["gt_masks"].dtype == ns["torch"].bool and "depth_m" not in batch
    assert ns["loss"].item() > 0 and ns["epoch"] == 1


def test_the_download_recipe(tiny_root, pipeline_out, tmp_path):
    """The data engineer's three commands on a root, as written: doctor, run, verify. OUT is a
    copy of the session's run of the same root, so the run finds its units done."""
    from instrack.cost import TERMS, CostModel
    from instrack.doctor import model_cache_path, inspect_scene

    root, _ = tiny_root
    out = tmp_path / "out"
    shutil.copytree(pipeline_out, out)
    # this machine's model for the root's size class, as a user who ran doctor before has it
    # (tests/test_doctor.py calibrates; here the recipe's commands are what is tested)
    r = max((inspect_scene(root, p.name) for p in (root / "data").iterdir()),
            key=lambda r: (r.width * r.height, r.faces))
    cache = model_cache_path((r.width, r.height, r.faces, bool(r.decoded)))
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(CostModel({st: {t: 0.1 for t in terms} for st, terms
                                           in TERMS.items()}, 0.2).to_json()))
    bin_dir = Path(sys.executable).parent
    p = run_bash("download", tmp_path, {"ROOT": str(root), "OUT": str(out),
                                         "PATH": f"{bin_dir}:/usr/bin:/bin"})
    doctor = json.loads((tmp_path / "doctor.json").read_text())
    assert "calibrated earlier" in p.stderr and all(s["estimate_s"] for s in doctor["scenes"])
    assert doctor and "nvs_sem_val: ok" in p.stdout and "dataset repository: ok" in p.stdout


def test_the_score_recipe(pipeline_out, tmp_path):
    from instrack.cli import main

    assert main(["bench", "run", "--model", "copy", "--no-floors", "--dataset",
                 str(pipeline_out), "--split", "val", "--report", str(tmp_path / "r")]) == 0
    bin_dir = Path(sys.executable).parent
    p = run_bash("score", tmp_path, {"OUT": str(pipeline_out),
                                      "PRED": str(tmp_path / "r" / "predictions" / "copy"),
                                      "PATH": f"{bin_dir}:/usr/bin:/bin"})
    ran = json.loads((tmp_path / "r" / "results.json").read_text())["copy"]["overall"]
    scored = json.loads((tmp_path / "scored" / "results.json").read_text())
    assert scored["copy"]["overall"] == ran
    assert "S-mIoU" in p.stdout
