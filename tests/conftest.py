"""Fixtures shared by the tests."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import browsers
import pytest
from _procs import Procs
from browsers import CHROMEDRIVER, CHROMIUM

# One BLAS thread in every process the tests start (inherited through the environment), unless
# the caller chose otherwise. The tests run tens of numpy processes side by side on 2 cores: a
# second OpenBLAS thread per process only spins (a loop of small SVDs costs twice the CPU in
# the same wall time) and its start-up costs each process ~30 ms of CPU. Results do not change:
# the equality tests compare runs made under the same setting.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Tests that take far longer than the rest (a long take, a time budget, a browser on a live take):
# under pytest-xdist they are handed out first, so that none of them starts last and then runs
# alone while the other workers are idle. The order of a serial run is left as collected.
LONG_FIRST = (
    "tests/test_soak.py::test_soak_no_frame_lost_memory_flat",
    "tests/test_capacity.py::test_launch_rate_auto_plays_at_the_rate_found",
    "tests/test_variants.py::",
    "tests/test_multihost.py::",
    "tests/test_deploy.py::test_two_hosts_on_loopback",
    "tests/test_view.py::",
    "tests/test_evaluate_simulate.py::test_experiment_small_end_to_end",
    "tests/test_reconnect.py::test_take_survives_router_restart",
    "tests/test_security.py::test_secured_multihost_take_via_run_host",
    "tests/test_report.py::",
    "tests/test_progress.py::test_simulate_quiet_off_a_terminal_and_with_json",
    "tests/test_replay.py::test_launch_view_serves_the_replay_once_the_take_is_over",
)


def _module_fixtures(item: pytest.Item) -> list[str]:
    """The module-scoped fixtures of ``item``'s own module that it uses."""
    info = getattr(item, "_fixtureinfo", None)
    module = item.nodeid.split("::", 1)[0]
    if info is None:
        return []
    return sorted(name for name in item.fixturenames
                  if (defs := info.name2fixturedefs.get(name))
                  and defs[-1].scope == "module" and defs[-1].baseid == module)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """For pytest-xdist (``--dist loadgroup``): tests that share a module-scoped fixture (a take,
    an experiment, a running view) go to one worker, which builds it once instead of once per
    worker, and so do all the tests that drive a browser (one headless chromium at a time renders
    in seconds; three side by side on 2 cores reach their page timeouts). Tests linked through
    any of these are one group. The LONG_FIRST tests are collected first, only in xdist workers
    (which all collect alike), so a serial run keeps the file order and sets each module fixture
    up once."""
    parent: dict[str, str] = {}

    def root(key: str) -> str:
        while parent.setdefault(key, key) != key:
            key = parent[key]
        return key

    keys = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        keys[item.nodeid] = [f"{module}:{name}" for name in _module_fixtures(item)]
        if "chromium" in getattr(item, "fixturenames", ()) \
                and item.get_closest_marker("browser_turns") is None:
            keys[item.nodeid].append("chromium")
        for key in keys[item.nodeid][1:]:
            parent[root(key)] = root(keys[item.nodeid][0])
    for item in items:
        if keys[item.nodeid]:
            item.add_marker(pytest.mark.xdist_group(root(keys[item.nodeid][0])))
    if hasattr(config, "workerinput"):
        items.sort(key=lambda it: not it.nodeid.startswith(LONG_FIRST))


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
    """Debian's chromium and chromedriver, installed once if missing (tests/browsers.py); the
    test skips with the reason where they cannot be installed."""
    why = browsers.ensure()
    if why is not None:
        pytest.skip(why)
    pytest.importorskip("selenium", reason="selenium is in the test extras")
    return CHROMIUM, CHROMEDRIVER


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item: pytest.Item):
    """One headless browser at a time on this machine: a test that uses ``chromium`` runs its
    body in the browser's turn (tests/browsers.py), so parallel workers (pytest-xdist) do not
    render WebGL pages side by side on a 2-core machine until a page-load timeout; a test
    marked ``browser_turns`` takes the turn itself, only while it renders."""
    if "chromium" not in getattr(item, "fixturenames", ()) \
            or item.get_closest_marker("browser_turns") is not None:
        yield
        return
    with browsers.turn():
        yield


_BROWSERS: dict[tuple[str, ...], Any] = {}  # this process's idle browsers, by their extra flags


def headless_chrome(chromium: tuple[str, str], size: str, *args: str) -> Any:
    """A headless Chrome driver on the system chromium and chromedriver (given both paths,
    Selenium Manager fetches nothing), keeping the browser console's log, its window ``size``
    ("W,H") and the extra flags ``args``. ``driver.quit()`` leaves the page (about:blank, which
    closes its connections) and keeps the browser for the next test of this process asking for
    the same flags, which gets it back resized, with the default page-load timeout and its
    console log emptied (starting chromium costs ~0.8 s of CPU, once per browser test
    otherwise); a browser that no longer answers is replaced. Each browser has a user-data-dir
    of its own (two browsers on one profile lock each other out when tests run in parallel);
    the session's end quits them and removes it."""
    driver = _BROWSERS.pop(args, None)
    if driver is not None:
        try:
            driver.get("about:blank")
            driver.set_window_size(*(int(v) for v in size.split(",")))
            driver.set_page_load_timeout(300)  # Selenium's default: a test sets its own
            driver.get_log("browser")  # what earlier pages logged is not this test's
        except Exception:
            driver.quit_browser()
            driver = None
    if driver is None:
        driver = _start_chrome(chromium, size, args)

    def keep() -> None:
        try:
            driver.get("about:blank")
        except Exception:
            driver.quit_browser()
            return
        if _BROWSERS.setdefault(args, driver) is not driver:
            driver.quit_browser()  # a browser with these flags is kept already

    driver.quit = keep
    return driver


def _start_chrome(chromium: tuple[str, str], size: str, args: tuple[str, ...]) -> Any:
    """A new headless chromium with a profile of its own; ``quit_browser()`` ends it and
    removes the profile."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="camsel-chrome-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium[0]
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={size}",
              f"--user-data-dir={profile}", *args):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        driver = webdriver.Chrome(service=Service(chromium[1]), options=opts)
    except BaseException:
        shutil.rmtree(profile, ignore_errors=True)
        raise
    quit_browser = driver.quit

    def quit_and_remove_profile() -> None:
        try:
            quit_browser()
        except Exception:
            pass  # already gone
        finally:
            shutil.rmtree(profile, ignore_errors=True)

    driver.quit_browser = quit_and_remove_profile
    return driver


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Quit the browsers kept for reuse (each pytest-xdist worker its own)."""
    while _BROWSERS:
        _BROWSERS.popitem()[1].quit_browser()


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
