"""Shared fixtures: the real ``tchi-web`` command in a subprocess, the bundled back, apps on free
ports, one headless Debian chromium (its flags also used by ``bench/app.py``), a real
PostgreSQL server; and the test tiers.

Tiers (markers, set here from the fixtures a test uses, or on the test): ``browser`` (drives
chromium), ``postgres`` (starts PostgreSQL), ``slow`` (builds or installs packages). The quick
tier for day-to-day work is ``pytest -m "not browser"``; plain ``pytest`` runs every test.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Headless Debian chromium with software WebGL, never a downloaded browser.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # viser drains its messages in animation frames: keep background pages rendering too.
    "--disable-renderer-backgrounding",
    "--disable-background-timer-throttling",
    "--disable-backgrounding-occluded-windows",
]


class Run:
    def __init__(self, proc: subprocess.CompletedProcess):
        self.rc = proc.returncode
        self.out = proc.stdout
        self.err = proc.stderr

    def json(self):
        return json.loads(self.out.strip().splitlines()[-1])


@pytest.fixture(scope="session", autouse=True)
def data_dir(tmp_path_factory):
    """tchi-web's data folder ($TCHI_WEB_DATA) for the run: the recordings of the apps and
    commands the tests start go there, never into the home folder."""
    folder = tmp_path_factory.mktemp("tchi-web-data")
    os.environ["TCHI_WEB_DATA"] = str(folder)
    return folder


@pytest.fixture
def cli():
    """``cli("solve", "--json", ...)`` runs ``python -m tchi_web`` and returns a `Run`."""

    def run(*args: str, timeout: float = 120.0) -> Run:
        proc = subprocess.run(
            [sys.executable, "-m", "tchi_web", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
        return Run(proc)

    return run


@pytest.fixture
def cli_here():
    """``cli_here("inspect", "--json", ...)``: `tchi_web.cli.main` in this process (no
    interpreter to start: a usage error costs milliseconds, not a second), its stdout and
    stderr captured, a `Run`. SIGINT and SIGTERM (which a long-running command takes) are
    given back afterwards."""
    import contextlib
    import io
    import signal

    from tchi_web.cli import common, main

    def run(*args: str) -> Run:
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        out, err = io.StringIO(), io.StringIO()
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = main(list(args))
        finally:
            for sig, handler in handlers.items():
                signal.signal(sig, handler)
            common._INSTALLED.clear()
        return Run(subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue()))

    return run


@pytest.fixture(scope="session")
def browser():
    """One headless Debian chromium for the whole run."""
    from playwright.sync_api import sync_playwright

    path = shutil.which("chromium")
    if path is None:
        pytest.fail("Debian's chromium is not installed (apt-get install chromium)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=CHROMIUM_FLAGS)
        yield b
        b.close()


def pytest_collection_modifyitems(items):
    """Mark each test with the tiers of the fixtures it uses."""
    for item in items:
        used = set(getattr(item, "fixturenames", ()))
        if "browser" in used:
            item.add_marker(pytest.mark.browser)
        if "postgres_url" in used:
            item.add_marker(pytest.mark.postgres)


@pytest.fixture(scope="module")
def back_scene():
    """The bundled back scene, loaded once per module (tests that change it restore it)."""
    from tchi_web.haptics import SCENES, load_scene

    return load_scene(SCENES / "back.toml")


@pytest.fixture(scope="module")
def back_app():
    """The app on the bundled back with the simulated fingertip at rest (one per module)."""
    from webpage import app_on

    app = app_on("back.toml", device="sim")
    app.start()
    yield app
    app.stop()


@pytest.fixture
def make_app():
    """``make_app(scene, start=True, **options)``: an app (`webpage.app_on`), started unless
    told not to, and stopped after the test."""
    from webpage import app_on

    apps = []

    def make(scene, *, start: bool = True, **options):
        app = app_on(scene, **options)
        apps.append(app)
        if start:
            app.start()
        return app

    yield make
    for app in apps:
        app.stop()


@pytest.fixture(autouse=True)
def _close_pages():
    """Close the pages a test opened with ``webpage.open_page``, also when it failed."""
    yield
    from webpage import OPEN_PAGES

    while OPEN_PAGES:
        page = OPEN_PAGES.pop()
        if not page.is_closed():
            page.close()


@pytest.fixture(scope="session")
def postgres_url():
    """A real PostgreSQL server (Debian's package): initdb and pg_ctl in a temporary folder,
    on 127.0.0.1 and a free port, stopped after the run. Its URL, database ``tchi``."""
    import glob
    import tempfile

    from webpage import free_port

    bins = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not bins:
        pytest.fail("PostgreSQL is not installed (apt-get install postgresql)")
    bindir = Path(bins[-1]).parent
    folder = Path(tempfile.mkdtemp(prefix="tchi-postgres-"))  # outside pytest's root-only tmp
    data = folder / "data"
    as_user: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root: run it as Debian's postgres user
        shutil.chown(folder, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    port = free_port()

    def run(*args: str) -> None:
        subprocess.run([*as_user, *args], check=True, capture_output=True, timeout=120)

    run(str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8")
    options = f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off"
    log = folder / "server.log"
    run(str(bindir / "pg_ctl"), "-D", str(data), "-o", options, "-l", str(log), "-w", "start")
    try:
        run(str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "tchi")
        yield f"postgresql://postgres@127.0.0.1:{port}/tchi"
    finally:
        run(str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop")
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session")
def firmware(tmp_path_factory) -> str:
    """The C firmware's POSIX UDP harness, built with the system's cc as its README says."""
    cc = shutil.which("cc")
    if cc is None:
        pytest.fail("no C compiler (apt-get install build-essential)")
    out = tmp_path_factory.mktemp("firmware") / "tchi-fw"
    src = ROOT / "firmware"
    build = subprocess.run(
        [cc, "-O2", "-std=c99", "-Wall", "-Wextra", "-Werror", "-o", str(out),
         str(src / "tchi_device.c"), str(src / "posix_udp.c"), "-lm"],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    return str(out)


@pytest.fixture
def emulator():
    """``emulator(*args)`` starts ``tchi-web emulate`` (a `processes.Emulator`), killed after
    the test if still running."""
    started = []

    def start(*args):
        from processes import Emulator

        e = Emulator(*args)
        started.append(e)
        return e

    yield start
    for e in started:
        if e.proc.poll() is None:
            e.proc.kill()
            e.proc.wait()
