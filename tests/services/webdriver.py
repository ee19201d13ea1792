"""A small W3C WebDriver client over httpx, for headless Chromium driven by ``chromedriver``.

Debian's ``chromium`` and ``chromium-driver`` packages provide both binaries; the protocol is
plain HTTP and JSON (https://www.w3.org/TR/webdriver2/), so the browser tests need no Python
package beyond httpx: start ``chromedriver --port=P``, open a session with the Chromium binary,
then navigate, find elements by CSS selector, click, type, run scripts and take screenshots.
"""

from __future__ import annotations

import base64
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import httpx

ELEMENT = "element-6066-11e4-a52e-4f735466cecf"  # the W3C element reference key


def find_browser() -> tuple[str, str] | None:
    """(chromium, chromedriver) paths: ``MEGOVISTA_CHROMIUM`` / ``MEGOVISTA_CHROMEDRIVER`` or the
    Debian binaries on PATH; None when either is missing."""
    chromium = os.environ.get("MEGOVISTA_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    driver = os.environ.get("MEGOVISTA_CHROMEDRIVER") or shutil.which("chromedriver")
    return (chromium, driver) if chromium and driver else None


class WebDriverError(AssertionError):
    pass


class StaleElement(WebDriverError):
    """The element left the page (it was re-rendered)."""


class Browser:
    """One headless Chromium session.

    Args:
        chromium, chromedriver: the binaries.
        port: a free port for chromedriver.
        width, height: the window size.
    """

    def __init__(self, chromium: str, chromedriver: str, port: int, width: int = 1440, height: int = 1000) -> None:
        self.profile = tempfile.mkdtemp(prefix="megovista-chromium-")
        self.log = open(Path(self.profile) / "chromedriver.log", "wb")
        self.proc = subprocess.Popen([chromedriver, f"--port={port}"], stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
        self.session = None
        deadline = time.monotonic() + 20
        while True:
            try:
                if self.http.get("/status").json()["value"]["ready"]:
                    break
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise WebDriverError("chromedriver did not start")
            time.sleep(0.1)
        args = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-extensions", "--no-first-run", f"--window-size={width},{height}",
                f"--user-data-dir={self.profile}/profile", "--force-device-scale-factor=1"]
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "pageLoadStrategy": "normal",
                                                 "goog:chromeOptions": {"binary": chromium, "args": args}}}}
        self.session = self._call("POST", "/session", caps)["sessionId"]

    # ---------------------------------------------------------------- protocol
    def _call(self, method: str, path: str, body: dict | None = None) -> Any:
        r = self.http.request(method, path, json=body if body is not None or method == "POST" else None)
        data = r.json()
        if r.status_code != 200:
            v = data.get("value", {})
            if v.get("error") == "stale element reference":
                raise StaleElement(f"{method} {path}: stale element")
            raise WebDriverError(f"{method} {path}: {v.get('error')}: {v.get('message', '')[:500]}")
        return data["value"]

    def _s(self, method: str, path: str, body: dict | None = None) -> Any:
        return self._call(method, f"/session/{self.session}{path}", body if body is not None else
                          ({} if method == "POST" else None))

    # ---------------------------------------------------------------- navigation and elements
    def get(self, url: str) -> None:
        self._s("POST", "/url", {"url": url})

    def script(self, js: str, *args: Any) -> Any:
        """Run ``js`` (a function body; ``arguments`` are ``args``) in the page."""
        return self._s("POST", "/execute/sync", {"script": js, "args": list(args)})

    def find_all(self, css: str) -> list[str]:
        return [e[ELEMENT] for e in self._s("POST", "/elements", {"using": "css selector", "value": css})]

    def find(self, css: str) -> str:
        found = self.find_all(css)
        if not found:
            raise WebDriverError(f"no element {css!r}")
        return found[0]

    def wait(self, css: str, timeout_s: float = 15.0, text: str | None = None,
             check: Callable[[], bool] | None = None) -> str:
        """The first element matching ``css`` once it exists (and contains ``text``, and
        ``check()`` holds)."""
        deadline = time.monotonic() + timeout_s
        last = ""
        while True:
            try:
                found = self.find_all(css)
                if found:
                    texts = [self.text(e) for e in found]
                    last = texts[0]
                    if (text is None or any(text in t for t in texts)) and (check is None or check()):
                        return next(e for e, t in zip(found, texts) if text is None or text in t)
            except StaleElement:  # the page re-rendered between two calls: look again
                pass
            if time.monotonic() > deadline:
                errors = self.script("return document.querySelector('#js-errors')?.textContent || ''")
                raise WebDriverError(f"timed out waiting for {css!r}" + (f" with {text!r}" if text else "")
                                     + f"; last text {last[:300]!r}; page errors {errors!r}")
            time.sleep(0.1)

    def wait_until(self, check: Callable[[], bool], what: str, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if check():
                    return
            except StaleElement:
                pass
            if time.monotonic() > deadline:
                raise WebDriverError(f"timed out waiting until {what}")
            time.sleep(0.1)

    def click(self, css: str) -> None:
        self.click_element(self.find(css))

    def click_element(self, element: str) -> None:
        self._s("POST", f"/element/{element}/click")

    def type(self, css: str, text: str) -> None:
        self._s("POST", f"/element/{self.find(css)}/value", {"text": text})

    def clear(self, css: str) -> None:
        self._s("POST", f"/element/{self.find(css)}/clear")

    def texts(self, css: str) -> list[str]:
        """The visible text of every element matching ``css``, read at once (no stale element)."""
        return self.script("return [...document.querySelectorAll(arguments[0])].map(e => e.innerText)", css)

    def attrs(self, css: str, name: str) -> list[str | None]:
        return self.script("return [...document.querySelectorAll(arguments[0])].map(e => e.getAttribute(arguments[1]))",
                           css, name)

    def text(self, element: str) -> str:
        return self._s("GET", f"/element/{element}/text")

    def attr(self, element: str, name: str) -> str | None:
        return self._s("GET", f"/element/{element}/attribute/{name}")

    # ---------------------------------------------------------------- screenshots
    def screenshot(self, path: Path, full_page: bool = True) -> Path:
        """A PNG of the viewport, or of the whole page (the window grown to the page's height)."""
        rect = self._s("GET", "/window/rect")
        self.script("window.scrollTo(0, 0)")
        if full_page:  # the window grows to the page; the chrome around the viewport is kept
            chrome = rect["height"] - int(self.script("return window.innerHeight"))
            for _ in range(3):
                h = int(self.script("return Math.ceil(document.documentElement.scrollHeight)"))
                if h <= int(self.script("return window.innerHeight")):
                    break
                self._s("POST", "/window/rect", {"width": rect["width"], "height": min(h + chrome, 4000)})
                time.sleep(0.3)
        png = base64.b64decode(self._s("GET", "/screenshot"))
        if full_page:
            self._s("POST", "/window/rect", {"width": rect["width"], "height": rect["height"]})
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(png)
        return Path(path)

    def close(self) -> None:
        if self.session is not None:
            try:
                self._call("DELETE", f"/session/{self.session}")
            except (WebDriverError, httpx.HTTPError, ValueError):
                pass
            self.session = None
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.http.close()
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)
