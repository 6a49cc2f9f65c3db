"""Fixtures shared by the tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from _procs import Procs

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


@pytest.fixture
def procs():
    """The processes a test starts (each its own process group); all stopped at the end, and
    the test fails if any group is still alive after that."""
    ps = Procs()
    try:
        yield ps
    finally:
        left = ps.stop_all()
        assert not left, f"process groups left running: {left}"


@pytest.fixture(scope="session")
def chromium() -> tuple[str, str]:
    """Debian's chromium and chromedriver, installed once if missing (as root, with apt); the
    test skips with the reason where they cannot be installed."""
    if not (shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER)):
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            pytest.skip("chromium/chromium-driver missing and cannot be installed (not root or no apt)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium", "chromium-driver"]):
            try:
                r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
            except subprocess.TimeoutExpired:
                pytest.skip(f"{' '.join(cmd)} timed out")
            if r.returncode != 0:
                pytest.skip(f"{' '.join(cmd)} failed: {r.stderr.strip()[-300:]}")
    pytest.importorskip("selenium", reason="selenium is in the test extras")
    return CHROMIUM, CHROMEDRIVER


def headless_chrome(chromium: tuple[str, str], size: str, *args: str) -> Any:
    """A headless Chrome driver on the system chromium and chromedriver (given both paths,
    Selenium Manager fetches nothing), keeping the browser console's log."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium[0]
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={size}",
              *args):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(chromium[1]), options=opts)


def page_counts(driver: Any, script: str, done: Callable[[dict], bool],
                timeout: float = 30.0) -> dict:
    """Run ``script`` (JavaScript returning an object of counts) every 0.2 s until
    ``done(counts)`` or ``timeout`` s; the last counts, for the caller to assert on."""
    deadline = time.monotonic() + timeout
    counts: dict = {}
    while time.monotonic() < deadline:
        counts = driver.execute_script(script)
        if done(counts):
            break
        time.sleep(0.2)
    return counts


def finish_page(driver: Any, tmp_path: Path, name: str) -> list[dict]:
    """The browser console's SEVERE entries so far; a screenshot of the page saved as
    ``tmp_path/<name>.png`` (and kept in results/screenshots/ for the README)."""
    severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    shot = tmp_path / f"{name}.png"
    driver.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    keep = Path(__file__).resolve().parents[1] / "results" / "screenshots"
    keep.mkdir(parents=True, exist_ok=True)
    shutil.copy(shot, keep / f"{name}.png")
    return severe
