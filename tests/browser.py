"""A headless Debian Chromium driven by Selenium through Debian's chromedriver (no browser
download), started as the machine allows: no sandbox as root, no background networking (the
network is closed), a fresh profile per driver."""

from __future__ import annotations

import shutil
import tempfile

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"

FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1400,1000", "--force-device-scale-factor=1",
         "--hide-scrollbars")


class Browser:
    """A started Chromium; ``driver`` is Selenium's. ``errors()`` drains the console's
    messages of level SEVERE (errors, failed loads, uncaught exceptions)."""

    def __init__(self):
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        if not shutil.which(CHROMIUM) or not shutil.which(CHROMEDRIVER):
            raise RuntimeError("Debian's chromium and chromium-driver are needed "
                               "(make setup installs them)")
        self._profile = tempfile.mkdtemp(prefix="instrack-chromium-")
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for a in FLAGS + (f"--user-data-dir={self._profile}",):
            opts.add_argument(a)
        opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
        self.driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
        self.console: list[dict] = []

    def get(self, url: str) -> None:
        self.driver.get(url)
        self.wait_for("document.readyState === 'complete'")

    def wait_for(self, js_condition: str, timeout: float = 20.0) -> None:
        from selenium.webdriver.support.ui import WebDriverWait

        WebDriverWait(self.driver, timeout).until(
            lambda d: d.execute_script(f"return Boolean({js_condition});"))

    def errors(self) -> list[dict]:
        logs = self.driver.get_log("browser")
        self.console += logs
        return [e for e in logs if e.get("level") == "SEVERE"]

    def quit(self) -> None:
        self.driver.quit()
        shutil.rmtree(self._profile, ignore_errors=True)
