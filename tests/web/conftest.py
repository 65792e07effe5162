"""The served demo and a real browser for the map page's tests.

The browser is Debian's Chromium, driven by Playwright (``playwright`` in the dev extras; its own browser
downloads are not used). When it is missing the test setup installs it with apt-get (the machine's root
user; CI sets ``PROCAB_REQUIRE_BROWSER=1`` and fails rather than skips without it); elsewhere the tests skip
saying how to install it."""

from __future__ import annotations

import fcntl
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from benchmarks.servers import free_port, wait_until_ok

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = Path(os.environ.get("PROCAB_TEST_ARTIFACTS", REPO / "test-artifacts"))


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def ensure_chromium() -> str:
    """The path of a Chromium, installed from Debian's packages when missing and possible."""
    found = _chromium()
    required = os.environ.get("PROCAB_REQUIRE_BROWSER") == "1"
    if found is None and hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("apt-get"):
        with open("/tmp/procab-chromium.lock", "w") as lock:  # one install at a time (pytest-xdist workers)
            fcntl.flock(lock, fcntl.LOCK_EX)
            if _chromium() is None:
                env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
                install = ["apt-get", "install", "-y", "-q", "--no-install-recommends", "chromium"]
                if subprocess.run(install, env=env, capture_output=True).returncode != 0:
                    subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True)
                    subprocess.run(install, env=env, capture_output=True)
        found = _chromium()
    if found is None:
        message = "the browser tests need Debian's chromium: apt-get install chromium (CI installs it)"
        if required:
            pytest.fail(message)
        pytest.skip(message)
    return found


def _procab(*args: str, env: dict[str, str], **kwargs) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from app.cli import main; main()", *args], env=env, text=True, **kwargs
    )


@dataclass(frozen=True)
class ServedDemo:
    base: str
    page_address: str  # what procab demo printed: /map#key=…
    origin: tuple[float, float]  # the example route the demo printed
    destination: tuple[float, float]
    output: str


@pytest.fixture(scope="session")
def served_demo(tmp_path_factory) -> Iterator[ServedDemo]:
    """What ``make run`` does: ``procab demo`` into a fresh data directory, then ``procab serve`` on a free
    port, as real processes; the page address and the example trip are read from what the demo printed."""
    data_dir = tmp_path_factory.mktemp("demo")
    port = free_port()
    env = {**os.environ, "PROCAB_DATA_DIR": str(data_dir)}
    demo = _procab("demo", "--port", str(port), env=env, capture_output=True, timeout=600)
    assert demo.returncode == 0, demo.stderr[-2000:]
    address = re.search(r"open (http://\S+/map#key=\S+)", demo.stdout)
    example = re.search(r"origin=([-\d.]+),([-\d.]+)&destination=([-\d.]+),([-\d.]+)", demo.stdout)
    assert address and example, demo.stdout
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_ok(f"{base}/healthz", server, 60, poll_s=0.3)
        values = [float(v) for v in example.groups()]
        yield ServedDemo(base, address.group(1), (values[0], values[1]), (values[2], values[3]), demo.stdout)
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


@pytest.fixture(scope="module")
def browser():
    """A headless Chromium (Debian's) under Playwright, for one test module: Playwright's sync API keeps its
    event loop running in the main thread while it is open, and a later test's ``asyncio.run`` in the same
    worker would refuse to start (the slowest files run first, so others follow the map page's)."""
    from playwright.sync_api import sync_playwright

    executable = ensure_chromium()
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        try:
            yield launched
        finally:
            launched.close()


@pytest.fixture
def page(browser):
    """A fresh page that records every request and every script error; screenshots go to ARTIFACTS."""
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    opened = context.new_page()
    opened.requests = []  # type: ignore[attr-defined]
    opened.errors = []  # type: ignore[attr-defined]
    opened.on("request", lambda request: opened.requests.append(request.url))
    opened.on("pageerror", lambda error: opened.errors.append(str(error)))
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        yield opened
    finally:
        context.close()
