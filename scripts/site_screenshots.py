"""The README's screenshots of an ``instrack browse`` site, in the tests' headless Chromium.

    python scripts/site_screenshots.py SITE OUTDIR [--sample KEY]

Writes OUTDIR/browse_index.png (the index) and OUTDIR/browse_sample.png (a sample page, the
full-size view of the prompt's reference frame with its prompt and two models' masks)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from browser import Browser  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("site", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--sample", default=None, help="sample key (default: the first with a box)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    b = Browser()
    try:
        base = a.site.resolve().as_uri()
        b.get(f"{base}/index.html")
        b.driver.save_screenshot(str(a.out / "browse_index.png"))
        key = a.sample or b.driver.execute_script(
            "return window.INSTRACK_INDEX.samples.find(r => r.types.box > 0).key;")
        b.get(f"{base}/sample.html?key={key}")
        b.wait_for("document.querySelectorAll('.tile').length > 0")
        rows = b.driver.find_elements("css selector", "#prompt-rows tr")
        box = next(r for r in rows if r.find_elements("css selector", "td")[2].text == "box")
        box.click()
        b.driver.save_screenshot(str(a.out / "browse_sample.png"))
        ref = b.driver.execute_script(
            "return window.INSTRACK_SAMPLE.prompts.find(p => p.prompt_id === arguments[0])"
            ".ref_frame;", box.get_attribute("data-pid"))
        b.driver.find_elements("css selector", ".tile")[ref].click()
        b.driver.save_screenshot(str(a.out / "browse_viewer.png"))
    finally:
        b.quit()


if __name__ == "__main__":
    main()
