"""Headless Chromium for the web console's end-to-end tests: Debian's /usr/bin/chromium driven by
Playwright (no browser download), with the flags this closed network needs (DEVELOPERS.md), and
a record of every page error and console error, so a test can require that the project's own
code raised none."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from playwright.sync_api import Browser, Page, expect, sync_playwright

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# How long a page may take to show what a test expects (ms; Playwright's default is 5 s): the tests
# check behaviour, not speed, on two shared cores where the server, the simulation and software
# WebGL compete.
expect.set_options(timeout=20_000)
# A test run leaves the tracked docs/console/*.png alone; `make screenshots` writes them there.
SCREENSHOTS = Path(os.environ.get("ULTRADP_SCREENSHOTS", Path(tempfile.gettempdir()) / "ultradp-screenshots"))


@dataclass
class Problems:
    """What the pages reported: uncaught exceptions and console errors, with their source URL."""

    page_errors: list[str] = field(default_factory=list)
    console_errors: list[tuple[str, str]] = field(default_factory=list)  # (url, text)

    def own(self, base_url: str) -> list[str]:
        """Those of the project's own code: any page error, and console errors from the console's files."""
        ours = [text for url, text in self.console_errors if url.startswith(f"{base_url}/console/")]
        return self.page_errors + ours


class Chromium:
    """One browser for a test module; ``page()`` opens a fresh context (own cookies) and page."""

    def __init__(self):
        self._playwright = sync_playwright().start()
        self.browser: Browser = self._playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        self.problems = Problems()
        self._contexts: list = []  # the pages' contexts, open until close_pages()

    def page(self, viewport: tuple[int, int] = (1366, 900)) -> Page:
        context = self.browser.new_context(viewport={"width": viewport[0], "height": viewport[1]})
        self._contexts.append(context)
        page = context.new_page()
        page.on("pageerror", lambda error: self.problems.page_errors.append(f"{page.url}: {error}"))

        def console(message) -> None:
            if message.type == "error":
                self.problems.console_errors.append((message.location.get("url", ""), message.text))

        page.on("console", console)
        return page

    def close_pages(self) -> None:
        """Close every page opened so far, also those of a test that failed before closing its
        own: a page left open goes on rendering its 3D view (in software, here)."""
        for context in self._contexts:
            context.close()
        self._contexts.clear()

    def close(self) -> None:
        self.browser.close()
        self._playwright.stop()


def screenshot(page: Page, name: str) -> Path:
    """A full-page screenshot (docs/console.md shows them: ``ULTRADP_SCREENSHOTS=docs/console``)."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path
