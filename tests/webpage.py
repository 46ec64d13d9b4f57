"""Helpers for the browser tests: pages of a real viser server in Debian's headless chromium.

Software WebGL on two cores is the budget: every page draws at `FRAME_RATE_HZ` (its animation
frames are paced by a timer), one that no test reads pixels of at `DRAFT_DPR`, and the
``conftest`` closes whatever page a test leaves open, also when the test fails, so one failure
cannot slow the next tests down.
"""

import time

import numpy as np
from conftest import ROOT

from tchi_web.app.viewer import free_port

SHOTS = ROOT / "out" / "screenshots"
TOKEN = "test-token"
FRAME_RATE_HZ = 6
"""Animation frames per second of a test page; viser draws and drains its messages in them
(software WebGL draws each frame on the CPU: 6 instead of 12 took the browser tests from 361 s
to 292 s here, each wait still ending when what it checks is there)."""
DRAFT_DPR = 0.25
"""Device pixels per CSS pixel of the 3D view of a page that no test looks at (viser's
``fixedDpr``): software WebGL's cost grows with the pixels drawn, the layout stays the same."""

PAGE_TIMEOUT_MS = 120_000
"""The longest any wait of a test page may take, ms (a ceiling: each wait ends when what it
checks is there)."""

OPEN_PAGES: list = []
"""Pages opened by `open_page`, closed by the ``conftest`` after each test."""

# requestAnimationFrame paced by one timer: the callbacks queued in a frame all run together, with
# one timestamp, as in a browser's frame, but FRAME_RATE_HZ times a second rather than 60.
_PACED_FRAMES = """
(() => {
  const frameMs = 1000 / FRAME_RATE_HZ;
  let queue = new Map(), nextId = 1, timer = null;
  const flush = () => {
    timer = null;
    const due = queue;
    queue = new Map();
    const now = performance.now();
    for (const cb of due.values()) {
      try { cb(now); } catch (e) { setTimeout(() => { throw e; }); }
    }
  };
  window.requestAnimationFrame = (cb) => {
    const id = nextId++;
    queue.set(id, cb);
    if (timer === null) timer = setTimeout(flush, frameMs);
    return id;
  };
  window.cancelAnimationFrame = (id) => { queue.delete(id); };
})();
""".replace("FRAME_RATE_HZ", str(FRAME_RATE_HZ))


__all__ = ["SHOTS", "TOKEN", "app_on", "drag_target", "free_port", "open_page", "wait_for"]


def app_on(scene, **options):
    """A `TchiApp` (not started) on ``scene`` (a bundled scene's name or a path), on a free
    port of 127.0.0.1 and the tests' instructor token: the one way the tests build an app.

    Lit "plain" unless told otherwise: the pages draw with software WebGL, where the environment
    map costs seconds of a core at every page load; the tests that judge the picture a user
    sees ask for the default, ``lighting="image"``.
    """
    from tchi_web.app.server import TchiApp
    from tchi_web.haptics import SCENES

    options.setdefault("port", free_port())
    options.setdefault("lighting", "plain")
    options.setdefault("instructor_token", TOKEN)
    return TchiApp(SCENES / scene if isinstance(scene, str) else scene, **options)


def wait_for(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def open_page(browser, url, *, sharp=False, width=1280, height=800, node="/tchi/fingertip"):
    """A page of ``url`` once viser has drawn ``node`` (the fingertip); closed after the test.

    ``sharp``: draw the 3D view at full resolution, for the tests that read its pixels (take
    them with `settled_screenshot`); other pages draw it at `DRAFT_DPR`.
    """
    page = browser.new_page(viewport={"width": width, "height": height})
    # Every wait of a page is for what it checks (an element, a function, a picture); on a busy
    # machine software WebGL can take a minute to draw, so none gives up at playwright's 30 s.
    page.set_default_timeout(PAGE_TIMEOUT_MS)
    OPEN_PAGES.append(page)
    page.add_init_script(_PACED_FRAMES)
    page.goto(url if sharp else f"{url.rstrip('/')}/?fixedDpr={DRAFT_DPR}")
    page.wait_for_function(  # software WebGL on two cores: a busy page can take a while
        "n => window.__viserMutable && window.__viserMutable.nodeRefFromName[n]",
        arg=node,
        timeout=90000,
    )
    return page


def settled_screenshot(page, path, *, columns: int = 860) -> np.ndarray:
    """The page's screenshot, (H, W, 3) int, once its picture has settled (the client fades the
    scene in, and software WebGL on two cores is slow): two shots 2 s apart whose 3D view (the
    first ``columns`` px) hardly differs. Written to ``path``."""
    from PIL import Image

    before = None
    image = None
    for _ in range(30):
        page.wait_for_timeout(2000)
        page.screenshot(path=str(path), timeout=90000)
        image = np.asarray(Image.open(path).convert("RGB"), dtype=int)
        if before is not None and np.abs(image - before)[:, :columns].mean() < 0.5:
            break
        before = image
    assert image is not None
    return image


def node_position(page, name):
    """Where the page draws a node, m: its three.js object, else the pose it was created at."""
    return np.array(
        page.evaluate(
            "n => { const r = window.__viserMutable.nodeRefFromName[n];"
            " if (r && r.position) return [r.position.x, r.position.y, r.position.z];"
            " const d = window.__viserMutable.nodePoseData[n]; return d ? d.position : null; }",
            name,
        )
    )


def input_for(page, label):
    """The input in the GUI row of ``label``."""
    row = page.locator("div.mantine-Flex-root", has=page.locator(f"label:text-is('{label}')"))
    return row.locator("input").first


def unlock(page):
    """Type the instructor token and wait for the role."""
    input_for(page, "Instructor token").fill(TOKEN, timeout=120000)
    page.get_by_role("button", name="Unlock instructor controls").click(timeout=120000)
    page.get_by_text("Instructor: controls unlocked.").wait_for(timeout=120000)


def drag_target(page, position):
    """What the page sends when /tchi/target's gizmo is dragged to ``position`` (m)."""
    page.evaluate(
        "p => window.__viserMutable.sendMessage({type: 'TransformControlsUpdateMessage',"
        " name: '/tchi/target', wxyz: [1, 0, 0, 0], position: p, owner: ''})",
        list(position),
    )
