"""The instructor demos of the paper's examples in the browser (a server of their own)."""

import pytest
from webpage import SHOTS, app_on, node_position, open_page, unlock, wait_for

from tchi_web.haptics.scene import SCENES


@pytest.fixture(scope="module")
def example_2():
    app = app_on("paper_example_2.toml")
    app.start()
    yield app
    app.stop()


def test_paper_example_2_shows_infeasible(browser, example_2):
    SHOTS.mkdir(parents=True, exist_ok=True)
    page = open_page(browser, example_2.url, sharp=True)
    page.get_by_text("NOT feasible").first.wait_for(timeout=60000)
    page.get_by_text("t2 = -0.187 N FAIL").wait_for(timeout=60000)
    state = page.evaluate(
        "() => window.__viserSceneTree.getState()['/tchi/projection/point'].message.props.color"
    )
    assert state == [220, 30, 30]  # red: P_int outside the base triangle
    point = node_position(page, "/tchi/projection/point")
    assert point == pytest.approx([-0.662, 0.0, -0.232], abs=1e-3)  # the paper's x0, z0
    page.wait_for_timeout(1500)
    page.screenshot(path=str(SHOTS / "paper_example_2.png"), timeout=90000)
    # The guided tour: Example 3 is feasible, its projection green.
    unlock(page)
    page.get_by_role("button", name="Example 3").click()
    page.get_by_text("t2 = +0.111 N pass").wait_for(timeout=60000)
    wait_for(
        lambda: (
            page.evaluate(
                "() => window.__viserSceneTree.getState()"
                "['/tchi/projection/point'].message.props.color"
            )
            == [20, 170, 60]
        ),
        what="a green projection point",
    )
    page.screenshot(path=str(SHOTS / "paper_example_3.png"), timeout=90000)
    page.close()


def test_an_infeasible_force_s_read_out_gives_its_true_distance_outside():
    """Outside the force set, a facet's plane can understate how far a force is from anything
    renderable (here 1.9x, past a vertex of the set); the read-out gives the distance to
    the nearest renderable force, the nearest map's residual."""
    import numpy as np

    from tchi_web import available_force_set, check_force, map_force
    from tchi_web.app.panels import verdict_text
    from tchi_web.app.view import Display
    from tchi_web.haptics.scene import load_scene

    scene = load_scene(SCENES / "paper_example_2.toml")
    p = np.asarray(scene.start)
    fs = available_force_set(scene.geometry, p, scene.limits)
    vertex = fs.vertices[int(np.argmax(np.linalg.norm(fs.vertices, axis=1)))]
    desired = vertex * 1.3  # out past the set's farthest corner
    mapped = map_force(scene.geometry, p, desired, scene.limits, "nearest")
    check = check_force(scene.geometry, p, desired, scene.limits)
    d = Display(
        position=p,
        desired=desired,
        rendered=mapped.force,
        tensions=mapped.tensions,
        check=check,
        force_set=fs,
    )
    text = verdict_text(d, scene)
    assert f"outside the force set by {mapped.error:.3f} N" in text
    assert mapped.error > 1.5 * abs(fs.margin(desired))  # the facet margin understated it
