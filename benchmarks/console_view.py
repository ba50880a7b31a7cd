"""How long the console's page stalls while it shows the 3D view, in a browser without a GPU.

A live console (``ultradp serve``, paced, with fault injection off) and Debian's headless Chromium
(``tests/browser.py``: software WebGL). For each variant, in one run: sign in as a clinician, let
the page settle, click **Start scan** (scripted policy) and measure

- ``click_to_post_s``: from the click to the page's ``POST /scans`` leaving it;
- ``post_answered_s``: from the click to the page taking in its answer (it heartbeats from then);
- the worst and the median lateness of a 100 ms ``setInterval`` on the page over ``--seconds``
  of the watched scan (``worst_stall_s``, ``median_stall_s``; stalls over 100 ms only, their
  count in ``stalls``).

Variants: ``no_view`` (the 3D view's iframe removed before the click: the baseline), ``view`` (the
page as it ships, the click 3 s after the view's canvas appeared) and ``view_at_once`` (the click
as soon as the canvas appeared, while the view draws its first frames). Prints a table and writes
``benchmarks/results/console_view.json``.

    python benchmarks/console_view.py [--seconds 15] [--runs 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT)]

from browser import Chromium  # noqa: E402
from playwright.sync_api import expect  # noqa: E402
from results_file import report  # noqa: E402

from reliability.live import LiveServer  # noqa: E402

STALLS = """() => { window.__stalls = []; let last = performance.now();
    setInterval(() => { const now = performance.now(); const late = now - last - 100;
                        if (late > 100) window.__stalls.push(late / 1000); last = now; }, 100); }"""


def one_scan(server: LiveServer, chromium: Chromium, view: bool, settle_s: float, seconds: float) -> dict:
    """One watched scan started from the page (``view``: with the 3D view), clicked ``settle_s``
    after the page was ready; its figures."""
    page = chromium.page()
    page.goto(f"{server.url}/console/")
    page.get_by_label("Access token").fill(server.tokens["clinician"])
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#who")).to_contain_text("clinician")
    page.locator("#policy").select_option("scripted")
    if view:
        page.frame_locator("#view3d").locator("canvas").first.wait_for(timeout=60_000)
    else:
        page.evaluate("() => document.getElementById('view3d').remove()")
    page.wait_for_timeout(settle_s * 1000)
    times: dict[str, float] = {}
    page.on(
        "request",
        lambda r: (
            times.setdefault("sent", time.monotonic()) if r.method == "POST" and r.url.endswith("/scans") else None
        ),
    )
    page.on(
        "response",
        lambda r: (
            times.setdefault("answered", time.monotonic())
            if r.request.method == "POST" and r.url.endswith("/scans")
            else None
        ),
    )
    page.evaluate(STALLS)
    clicked = time.monotonic()
    page.get_by_role("button", name="Start scan").click()
    page.wait_for_timeout(seconds * 1000)  # Playwright dispatches the page's events meanwhile
    stalls = page.evaluate("window.__stalls")
    page.keyboard.press("Escape")  # abort
    page.wait_for_timeout(2000)
    chromium.close_pages()
    return {
        "click_to_post_s": round(times.get("sent", float("nan")) - clicked, 2),
        "post_answered_s": round(times.get("answered", float("nan")) - clicked, 2),
        "worst_stall_s": round(max(stalls, default=0.0), 3),
        "median_stall_s": round(statistics.median(stalls), 3) if stalls else 0.0,
        "stalls": len(stalls),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="of each watched scan measured")
    parser.add_argument("--runs", type=int, default=2, help="scans per variant, alternating")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "console_view.json")
    args = parser.parse_args()
    server = LiveServer(Path(tempfile.mkdtemp(prefix="console-view-"))).start()
    chromium = Chromium()
    try:
        variants = {"no_view": (False, 3.0), "view": (True, 3.0), "view_at_once": (True, 0.0)}
        runs: dict[str, list[dict]] = {variant: [] for variant in variants}
        for _ in range(args.runs):
            for variant, (view, settle_s) in variants.items():
                runs[variant].append(one_scan(server, chromium, view, settle_s, args.seconds))
    finally:
        chromium.close()
        server.kill()
    report(args.out, {f"{variant}.{key}": [run[key] for run in rows]
                      for variant, rows in runs.items() for key in rows[0]})  # fmt: skip


if __name__ == "__main__":
    main()
