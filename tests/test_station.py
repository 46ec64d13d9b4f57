"""The station (the app's one owner of state) without a browser, its panels driven by a
headless websocket client of a real viser server, and the trial metrics the servo process
follows from every tick."""

import dataclasses
import itertools
import math
import os
import time

import numpy as np
import pytest
from guiclient import GuiClient, panel_of
from webpage import TOKEN, wait_for

from tchi_web.app.panels import DesignPanel, DevicePanel, ForcePanel, RolePanel
from tchi_web.app.station import Station
from tchi_web.app.view import slice_colours, slice_legend, tour_caption
from tchi_web.core import Geometry, TchiError
from tchi_web.design import Design, Task, evaluate
from tchi_web.devices import ServoGroup, ServoLoop, open_device
from tchi_web.devices.process import LoopProcess, ResetMetrics
from tchi_web.devices.recording import (
    ROW_DTYPE,
    RecordingError,
    Retention,
    prune_recordings,
    read_recording,
)
from tchi_web.haptics import SCENES, load_scene
from tchi_web.haptics.scene import TOUCH_RADIUS_M, ContactMetrics


def test_a_station_asks_the_servo_process_and_tells_its_listeners_the_answers():
    """Every edit is a request the servo process answers: the station's device holds what it
    answered (the motors cap t_max), its listeners hear of it, and the tour, the force panel,
    the workspace slice and the roles work on it."""
    station = Station(SCENES / "paper_example_2.toml", devices="sim", record=False)
    heard = []
    station.subscribe(lambda change, k: heard.append((change, k)))
    station.start()
    device = station.devices[0]
    try:
        wait_for(lambda: device.link.state is not None, what="the loop's first state")
        answer = device.link.wait(device.set_geometry(1.0, 1.1))
        assert answer is not None and answer.slot.geometry == Geometry(1.0, 1.1)
        assert (device.geometry.lx, device.geometry.lz) == (1.0, 1.1)
        assert heard[-1] == ("settings", 0)
        answer = device.link.wait(device.set_limits(0.1, 1000.0, 0.01))  # capped by the motors
        assert answer is not None and answer.note.startswith("the device caps t_max at 16.638 N")
        assert device.limits.t_max == pytest.approx(device.slot.hardware.t_max)
        assert device.note == answer.note
        with pytest.raises(ValueError, match="t_min"):
            device.set_limits(5.0, 1.0, 0.01)
        station.show_paper_example(2)  # the paper's pose and Example 2's force
        assert station.tour.step == 2 and "Example 2" in tour_caption(station)
        assert (device.geometry.lx, device.limits.t_min) == (0.8, 0.0)
        assert device.force_source == "typed" and heard[-1] == ("tour", 0)
        wait_for(
            lambda: np.allclose(
                device.compute_display().position, (-0.525, 0.2747, -0.0944), atol=2e-3
            ),
            what="the finger at the paper's pose",
        )
        check = device.set_force(
            source="typed", typed=(-0.5, -1.0, -0.5), strategy="nearest", show_force_set=True
        )
        assert check is not None and not check.feasible  # Example 2 is infeasible
        d = device.compute_display()
        assert d.force_set is not None and np.allclose(d.desired, (-0.5, -1.0, -0.5))
        station.back_to_the_scene()  # what the tour found: the edits above
        assert station.tour.step == 0 and heard[-1] == ("tour", 0)
        assert (device.geometry.lx, device.limits.t_min) == (1.0, 0.1)
        with pytest.raises(TchiError, match="direction"):
            device.workspace_slice(np.zeros(3), 0.3, "feasible")
        piece = device.workspace_slice(np.array([0.0, -1.0, 0.0]), 0.3, "largest force")
        assert piece.points.shape == (120 * 120, 3) and piece.values.shape == (120 * 120,)
        assert slice_legend(piece).startswith("Slice at y = 0.3 m")
        assert slice_colours(piece).dtype == np.uint8
        assert not station.unlock(7, "wrong") and not station.is_instructor(7)
        assert station.unlock(7, station.token) and station.is_instructor(7)
        station.forget(7)
        assert not station.is_instructor(7)
    finally:
        station.stop()


def test_the_panels_without_a_browser(make_app):
    """Two websocket clients of a real viser server: a viewer's edit is refused and put back;
    an instructor's reaches the station and every other client's widgets."""
    app = make_app("wall.toml", device="sim", record=False)
    state = app.station.devices[0]
    lx = state.geometry.lx
    viewer = GuiClient(app.url)
    viewer_device = panel_of(app, DevicePanel, set())
    instructor = GuiClient(app.url)
    ids = {viewer_device.client.client_id}
    device = panel_of(app, DevicePanel, ids)
    role = panel_of(app, RolePanel, ids)
    force = panel_of(app, ForcePanel, ids)
    try:
        viewer.set(viewer_device.lx, lx + 0.2)  # a viewer: refused, the widget put back
        wait_for(lambda: viewer.seen("Unlock the instructor role"), what="the refusal")
        assert state.geometry.lx == lx and viewer_device.lx.value == lx
        instructor.set(role.token, TOKEN)
        wait_for(lambda: role.token.value == TOKEN, what="the token typed")
        instructor.click(role.unlock)
        wait_for(lambda: app.is_instructor(device.client), what="the role unlocked")
        wait_for(lambda: not device.lx.disabled, what="the instructor's widgets enabled")
        assert viewer_device.lx.disabled
        instructor.set(device.lx, lx + 0.2)
        wait_for(lambda: state.geometry.lx == pytest.approx(lx + 0.2), what="Lx answered")
        wait_for(lambda: viewer_device.lx.value == pytest.approx(lx + 0.2), what="synced")
        instructor.set(force.source, "typed")
        wait_for(lambda: state.force_source == "typed", what="the typed force")
        assert force.source.value == "typed"
    finally:
        viewer.close()
        instructor.close()
    wait_for(lambda: not app.panels, what="the departed clients' panels dropped")


def test_the_servo_loop_feeds_every_tick_to_its_observers():
    """The trial's metrics follow every tick: the peak force is the largest rendered force of
    all ticks in contact, not of the ones a 40 Hz publisher happened to sample."""
    scene = load_scene(SCENES / "wall.toml")
    device = open_device("sim?script=push&speed=0.1", scene, rate_hz=1000.0)
    loop = ServoLoop(device, scene, realtime=False)
    metrics = ContactMetrics(np.zeros((0, 3)), [], TOUCH_RADIUS_M)
    ticks = []
    loop.observers.append(lambda tick: metrics.observe(tick.step.t, tick.step))
    loop.observers.append(ticks.append)
    stats = ServoGroup([loop]).run(2.0)
    assert len(ticks) == stats.ticks == 2000
    forces = [math.hypot(*t.step.rendered) for t in ticks if t.step.in_contact]
    assert forces and metrics.peak_n == max(forces)
    sampled = max(math.hypot(*t.step.rendered) for t in ticks[::25] if t.step.in_contact)
    assert metrics.peak_n >= sampled
    pairs = list(itertools.pairwise(ticks))
    path = sum(math.dist(a.step.position, b.step.position) for a, b in pairs)
    contact = sum(b.step.t - a.step.t for a, b in pairs if b.step.in_contact)
    assert metrics.path_m == pytest.approx(path, rel=1e-9)
    assert metrics.contact_s == pytest.approx(contact, rel=1e-9)


@pytest.mark.slow
def test_the_servo_process_publishes_the_trial_metrics_and_resets_them():
    scene = load_scene(SCENES / "back.toml")
    sites = list(scene.anatomy.sites)
    loop = LoopProcess(scene.path, {"tchi": "sim?script=palpate"})
    loop.start()
    (device,) = loop.devices
    try:
        wait_for(lambda: device.state is not None, what="the loop's first state")
        wait_for(lambda: device.metrics(sites).touched, timeout=30, what="a site palpated")
        before = device.metrics(sites)
        assert before.path_m > 0 and before.peak_n > 0 and before.contact_s > 0
        assert set(before.touched) <= set(sites)
        loop.send(ResetMetrics())
        wait_for(lambda: device.metrics(sites).path_m < before.path_m, what="the reset")
        reset_at = loop.time_s
        wait_for(lambda: loop.time_s > reset_at + 0.2, what="0.2 s of the loop's own clock")
        after = device.metrics(sites)
        assert 0 < after.path_m < before.path_m
    finally:
        loop.stop()


def _old_recording(folder, name: str, n_bytes: int, age_days: float, notes: bool = False):
    path = folder / name
    path.write_bytes(b"\0" * n_bytes)
    if notes:
        (folder / (name + ".notes")).write_text('{"t": 0.0, "kind": "trial", "text": "1"}\n')
    when = time.time() - age_days * 86400.0
    os.utime(path, (when, when))
    return path


def test_the_retention_deletes_the_oldest_recordings_first_and_never_the_one_being_written(
    tmp_path,
):
    """Newest first up to the size, none past the age; notes go with their recording; the
    recording being written is kept whatever its size or age, and counts in the total."""
    new = _old_recording(tmp_path, "new.tchi", 400, 0.1)
    mid = _old_recording(tmp_path, "mid.tchi", 400, 1.0, notes=True)
    old = _old_recording(tmp_path, "old.tchi", 400, 2.0, notes=True)
    ancient = _old_recording(tmp_path, "ancient.tchi", 10, 40.0)
    other = tmp_path / "notes.txt"
    other.write_text("not a recording")
    writing = _old_recording(tmp_path, "writing.tchi", 5000, 90.0)
    deleted = prune_recordings(
        tmp_path, Retention(max_bytes=6000, max_age_s=30 * 86400.0), keep=[writing]
    )
    # the one kept first, then newest first: writing (5000 B, kept although older than 30
    # days), new (5400), mid with its notes (5841), old (6282 > 6000), ancient (past the age)
    assert deleted == [ancient, old]
    assert not (tmp_path / "old.tchi.notes").exists()
    assert {p.name for p in tmp_path.iterdir()} == {
        "new.tchi", "mid.tchi", "mid.tchi.notes", "writing.tchi", "notes.txt"
    }  # fmt: skip
    # the one being written alone fills the size: every other goes, oldest first
    kept = Retention(max_bytes=5000, max_age_s=None)
    assert prune_recordings(tmp_path, kept, keep=[writing]) == [mid, new]
    assert writing.exists()
    with pytest.raises(TchiError, match="max_bytes must be positive, got 0"):
        Retention(max_bytes=0)
    assert Retention().describe() == "the newest 5 GB of recordings, none older than 30 days"


@pytest.mark.slow
def test_a_station_holds_its_recordings_folder_to_the_retention(tmp_path):
    """At the start the folder is pruned to make room; a recording that alone grows past the
    whole size stops with the reason, while the loop runs on."""
    stale = _old_recording(tmp_path, "stale.tchi", 100, 45.0)
    recent = _old_recording(tmp_path, "recent.tchi", 100, 1.0)
    station = Station(
        SCENES / "wall.toml",
        devices="sim?script=push",
        recordings=tmp_path,
        retention=Retention(max_bytes=300_000, max_age_s=30 * 86400.0),
    )
    assert station.start() == ""
    try:
        assert station.pruned == [stale] and recent.exists()
        recording = station.recording
        assert recording is not None
        wait_for(lambda: station.check_retention() != "", timeout=60, what="the size reached")
        assert station.recording is None
        assert station.record_error == (
            f"{recording.name} reached 300 kB, the most the recordings folder keeps"
        )
        assert not recent.exists()  # the recording under way came first, then the size ran out
        ticks = station.process.stats.ticks
        wait_for(lambda: station.process.stats.ticks > ticks + 100, what="the loop running on")
    finally:
        station.stop()
    assert len(read_recording(recording)) > 300_000 // ROW_DTYPE.itemsize - 100


def test_the_design_panel_follows_the_device_and_saves_the_report(make_app):
    """The Design panel's table is the design study of the device as it stands: an
    instructor's new base changes it in every browser; the skin can be coloured by the margin;
    the report downloads."""
    app = make_app("back.toml", device="sim", record=False)
    page = GuiClient(app.url)
    try:
        design = panel_of(app, DesignPanel, set())
        device = panel_of(app, DevicePanel, set())
        scene = app.station.scene
        skin = scene.anatomy.skin
        task = Task.push(skin.triangles_center, skin.face_normals, 5.0)

        def share(lx: float) -> str:
            d = Design.of(scene.geometry, scene.hardware, scene.limits).but(lx=lx)
            return f"{evaluate(d, task).share:.1%}"

        def shown(lx: float) -> bool:
            return f"| the task renders at | {share(lx)} of " in design.table.content

        wait_for(lambda: shown(1.2), what="the study of the scene's base")
        assert "**back**: its tissue's slope dF/dd up to the 12 N cap" in design.table.content
        page.unlock(TOKEN)
        page.set(device.lx, 0.9)
        wait_for(lambda: shown(0.9), what="the study of the new base")
        assert share(0.9) != share(1.2)
        page.set(design.show, True)
        wait_for(lambda: page.seen("/design/margin"), what="the margin drawn")
        page.click(design.save)  # the whole report, with its sensitivity table: seconds
        wait_for(lambda: page.seen("tchi-design-report.html"), 120.0, "the report sent")
    finally:
        page.close()


def test_a_station_runs_its_loop_at_the_rate_asked(tmp_path, cli_here):
    """``serve --rate``: the servo process ticks at it (the recording's clock steps by its
    period, its header says it) and the design study's stability bounds use it."""
    from tchi_web.design.study import delay_stable_stiffness, stable_stiffness

    station = Station(SCENES / "back.toml", devices="sim", rate_hz=2000.0, recordings=tmp_path)
    station.start()
    try:
        assert station.rate_hz == 2000.0
        wait_for(lambda: station.recording is not None, what="the recording")

        def recorded() -> int:
            try:
                return len(read_recording(station.recording))
            except RecordingError:  # the servo process has not opened it yet
                return 0

        wait_for(lambda: recorded() > 400, what="ticks recorded")
        recording = read_recording(station.recording)
        assert recording.meta["rate_hz"] == 2000.0
        steps = np.diff(recording.data["t"])
        assert np.median(steps) == pytest.approx(0.0005, rel=1e-3)  # the loop clock, per tick
        design = station.devices[0].design()
        assert design.rate_hz == 2000.0
        design = dataclasses.replace(design, damping_ns_per_m=2.0)  # a mechanism's damping
        b, damping = design.damping_ns_per_m, design.virtual_damping_ns_per_m
        period = 1 / 2000.0
        assert stable_stiffness(design) == pytest.approx(2 * (b - abs(damping)) / period)
        delay = period + design.link_latency_s  # one period of computation, and the link's
        assert delay_stable_stiffness(design) == pytest.approx(
            (b - abs(damping)) / (period / 2 + delay)
        )
    finally:
        station.stop()
    bad = cli_here("serve", "--rate", "5")
    assert bad.rc == 2 and "--rate must be 10..20000 Hz, got 5" in bad.err
    assert len(bad.err.strip().splitlines()) == 1
