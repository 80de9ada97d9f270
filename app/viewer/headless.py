"""A headless Chromium client of the viewer, for the browser test, the overhead benchmark
and the README screenshot (not used by ``gassidy-viewer`` itself). Needs the Python
``playwright`` package and a Chromium binary (Debian's ``/usr/bin/chromium``; no
browser download)."""
from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["CHROMIUM_ARGS", "chromium_path", "missing_reason", "chromium"]

#: Software GL (no GPU on CI), no background traffic (the machines are offline).
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]


def chromium_path() -> str | None:
    """$GASSIDY_CHROMIUM, else /usr/bin/chromium, else chromium / chromium-browser on PATH."""
    for cand in (os.environ.get("GASSIDY_CHROMIUM"), "/usr/bin/chromium"):
        if cand and os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    return shutil.which("chromium") or shutil.which("chromium-browser")


def missing_reason() -> str | None:
    """Why a headless client cannot run here, or None when it can."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the Python package 'playwright' is not installed (pip install playwright)"
    if chromium_path() is None:
        return "no Chromium binary (apt-get install chromium, or set GASSIDY_CHROMIUM)"
    return None


@contextmanager
def chromium() -> Iterator[object]:
    """A launched headless Chromium (a playwright Browser); closed on exit."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser
        finally:
            browser.close()
