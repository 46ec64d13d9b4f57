"""The results store on a real SQLite file and a real PostgreSQL server (started by the
``postgres_url`` fixture): round trips, a session killed mid-way, concurrent stations."""

import signal
import subprocess
import sys
import time

import pytest
import sqlalchemy as sa
from conftest import ROOT

from tchi_web.training import SimulatedStudent, TrainingSession, open_store
from tchi_web.training.store import SCHEMA_VERSION, StoreError, default_url


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'training.db'}"
    base = request.getfixturevalue("postgres_url")
    # one fresh database per test
    name = f"t{time.monotonic_ns()}"
    engine = sa.create_engine(
        base.replace("postgresql://", "postgresql+psycopg://"), isolation_level="AUTOCOMMIT"
    )
    with engine.connect() as conn:
        conn.execute(sa.text(f"CREATE DATABASE {name}"))
    engine.dispose()
    return base.rsplit("/", 1)[0] + "/" + name


@pytest.fixture(scope="module")
def scene(back_scene):
    """The shared back scene (conftest), under this module's name for it."""
    return back_scene


def test_a_course_round_trips(url, scene):
    store = open_store(url, station="station-1")
    student = SimulatedStudent(0.25, seed=2, perceive="ideal")
    practice = student.do_session(TrainingSession(scene, student="ann", store=store, seed=2))
    test = student.do_session(TrainingSession(scene, student="ann", kind="test", store=store))
    student.do_session(TrainingSession(scene, student="bob", store=store, seed=3))
    assert store.students() == ["ann", "bob"]
    rows = store.sessions_of("ann")
    assert [r.kind for r in rows] == ["practice", "test"]
    assert rows[0].weber == pytest.approx(practice.weber_fraction)
    assert (rows[0].weber_low, rows[0].weber_high) == pytest.approx(practice.weber_ci)
    assert rows[1].trials == 28 and rows[1].accuracy == pytest.approx(test.accuracy)
    stored = store.trials_of(rows[0].id)
    assert stored == practice.trials  # every field, the touched sites included
    table = {r.student: r for r in store.class_table()}
    assert table["ann"].sessions == 2 and table["ann"].latest_weber == pytest.approx(
        test.weber_fraction
    )
    n = len(practice.trials) + 28
    assert table["ann"].trials == n
    right = sum(t.correct for t in practice.trials + test.trials)
    assert table["ann"].accuracy == pytest.approx(right / n)
    csv = store.export_csv("ann").splitlines()
    assert csv[0].startswith("student,session,kind,method,station,number,site,difference")
    assert len(csv) == 1 + n and all(line.startswith("ann,") for line in csv[1:])
    assert store.delete_student("ann") == n
    assert store.students() == ["bob"] and store.sessions_of("ann") == []
    with pytest.raises(StoreError, match="no student 'ann'"):
        store.delete_student("ann")
    store.close()
    again = open_store(url)  # reopening keeps everything and the schema version
    assert again.students() == ["bob"]
    with again.engine.connect() as conn:
        version = conn.execute(sa.text("SELECT value FROM meta")).scalar()
    assert int(version) == SCHEMA_VERSION


def test_a_newer_schema_and_a_bad_url_are_refused(tmp_path):
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    store = open_store(url)
    with store.engine.begin() as conn:
        conn.execute(sa.text("UPDATE meta SET value = '99' WHERE key = 'schema_version'"))
    with pytest.raises(StoreError, match="version 99, newer"):
        open_store(url)
    with pytest.raises(StoreError, match="nope"):
        open_store("nope://x")
    with pytest.raises(StoreError, match=r"127\.0\.0\.1"):
        open_store("postgresql://u@127.0.0.1:9/none")


def test_the_default_store_is_one_sqlite_file_in_wal_mode(tmp_path, monkeypatch):
    monkeypatch.setenv("TCHI_WEB_DATA", str(tmp_path / "data"))
    assert default_url() == f"sqlite:///{tmp_path / 'data' / 'training.db'}"
    store = open_store()
    assert (tmp_path / "data" / "training.db").is_file()
    with store.engine.connect() as conn:
        assert conn.execute(sa.text("PRAGMA journal_mode")).scalar() == "wal"


CHILD = """
import sys
from tchi_web.haptics.scene import load_scene
from tchi_web.training import SimulatedStudent, TrainingSession, open_store
store = open_store(sys.argv[1], station=sys.argv[2])
scene = load_scene("back.toml")
student = SimulatedStudent(0.2, seed=int(sys.argv[3]), perceive="ideal")
for k in range(int(sys.argv[4])):
    session = TrainingSession(scene, student=sys.argv[5] if k % 2 else "shared", store=store,
                              seed=k, max_trials=20)
    while not session.finished:
        session.next_trial()
        feedback = session.answer(student.palpate_and_answer(session, 0.2), 1.0)
        print(len(session.results), flush=True)
        if len(session.results) == int(sys.argv[6]):
            sys.stdin.readline()  # held here until the parent kills it (or lets it go on)
    session.finish()
print("done", flush=True)
"""


def test_a_session_killed_mid_way_keeps_every_answered_trial(url):
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, url, "killed", "1", "1", "x", "7"],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    answered = 0
    while answered < 7:
        answered = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    store = open_store(url)
    (row,) = store.sessions_of("shared")
    assert row.finished is None and row.weber is None  # never scored
    trials = store.trials_of(row.id)
    assert len(trials) >= answered
    assert [t.number for t in trials] == list(range(1, len(trials) + 1))


@pytest.mark.slow
def test_concurrent_stations_lose_nothing(url):
    open_store(url).close()  # create the schema first, as the first station does
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", CHILD, url, f"station-{k}", str(k), "4", f"own-{k}", "0"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(3)
    ]
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        assert out.strip().endswith("done")
    store = open_store(url)
    table = {r.student: r for r in store.class_table()}
    assert set(table) == {"shared", "own-0", "own-1", "own-2"}  # "shared" created once
    assert table["shared"].sessions == 6 and all(table[f"own-{k}"].sessions == 2 for k in range(3))
    assert sum(r.trials for r in table.values()) == 12 * 20
    assert {s.method for s in store.sessions_of("shared")} == {"staircase"}
