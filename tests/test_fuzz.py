"""Fuzzers for every parser that takes outside input (bounded here; ``bench/fuzz.py`` runs them
for long): the frame decoder and both transports' resync, the sequence tracker, scene files,
trajectory CSVs, recordings, notes and the training store's file. No input may raise anything
but the documented error, hang, or grow the decoder's buffer past one frame."""

from __future__ import annotations

import contextlib
import os
import sqlite3
from pathlib import Path

import pytest
from conftest import ROOT
from fuzzing import (
    FRAME_SEEDS,
    SCENE_SEEDS,
    mutate,
    scene_variant,
    toml_text,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tchi_web.devices.protocol import (
    CRC,
    HEADER,
    MAX_PAYLOAD,
    Command,
    DeviceInfo,
    FrameError,
    LinkStats,
    Sample,
    SequenceTracker,
    StreamDecoder,
    decode,
)
from tchi_web.devices.recording import Recorder, RecordingError, read_notes, read_recording
from tchi_web.haptics.scene import SceneError, load_scene
from tchi_web.haptics.trajectory import TrajectoryError, read_trajectory
from tchi_web.training.store import StoreError, open_store

FUZZ = settings(  # the same cases every run: CI stays deterministic, bench/fuzz.py explores
    max_examples=int(os.environ.get("TCHI_FUZZ_EXAMPLES", "100")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@FUZZ
@given(st.one_of(st.binary(max_size=400), st.builds(mutate, st.sampled_from(FRAME_SEEDS),
                                                     st.randoms())))  # fmt: skip
def test_the_frame_decoder_raises_only_frame_errors(data):
    try:
        frame = decode(data)
    except FrameError:
        return
    for unpack in (Sample.unpack, Command.unpack, DeviceInfo.unpack):
        with contextlib.suppress(FrameError):
            unpack(frame.payload)


@FUZZ
@given(
    chunks=st.lists(st.one_of(st.binary(max_size=120), st.sampled_from(FRAME_SEEDS)), max_size=40),
    cuts=st.randoms(),
)
def test_the_stream_decoder_resyncs_on_any_bytes_and_finds_every_frame(chunks, cuts):
    """Garbage and frames fed in pieces of any size: the decoder never raises, keeps at most
    one frame of bytes, and returns every intact frame that follows garbage."""
    stream = b"".join(chunks)
    decoder = StreamDecoder()
    got = []
    i = 0
    while i < len(stream):
        n = cuts.randint(1, 64)
        got += decoder.feed(stream[i : i + n])
        assert len(decoder._buffer) <= HEADER.size + MAX_PAYLOAD + CRC.size
        i += n
    sent = [decode(c) for c in chunks if c in FRAME_SEEDS]
    # a frame can only be lost if garbage before it forged a whole valid header and CRC
    assert sum(f in got for f in sent) >= len(sent) - sum(c not in FRAME_SEEDS for c in chunks)


@FUZZ
@given(st.lists(st.integers(0, 2**32 - 1), max_size=300))
def test_the_sequence_tracker_takes_any_numbers(seqs):
    tracker = SequenceTracker(stats=LinkStats())
    for s in seqs:
        tracker.accept(s)
    stats = tracker.stats
    assert min(stats.lost, stats.duplicated, stats.reordered, stats.jumped) >= 0
    assert stats.lost <= 1024 * len(seqs) and stats.received <= len(seqs)


@FUZZ
@given(seed=st.sampled_from(SCENE_SEEDS), rng=st.randoms(), how=st.sampled_from(["text", "tree"]))
def test_scene_files_raise_only_scene_errors(tmp_path, seed, rng, how):
    text = (
        mutate(seed.encode(), rng).decode("utf-8", "replace")
        if how == "text"
        else (toml_text(scene_variant(seed, rng)))
    )
    path = tmp_path / "fuzz.toml"
    path.write_text(text)
    with contextlib.suppress(SceneError):
        load_scene(path)


@FUZZ
@given(st.one_of(
    st.text(max_size=300),
    st.lists(st.lists(st.one_of(st.floats(), st.text(max_size=5), st.integers()), max_size=5),
             max_size=20).map(lambda rows: "t,x,y,z\n" + "\n".join(
                 ",".join(str(v) for v in r) for r in rows)),
))  # fmt: skip
def test_trajectory_csvs_raise_only_trajectory_errors(tmp_path, text):
    path = tmp_path / "fuzz.csv"
    data = text.encode()
    path.write_bytes(data if len(data) % 3 else data + b"\xff\xfe")  # and bytes not UTF-8
    with contextlib.suppress(TrajectoryError):
        read_trajectory(path)


def _recording_seed() -> bytes:
    """A small valid recording (20 ticks on the wall), as bytes."""
    import tempfile

    from tchi_web.devices.recording import TickState
    from tchi_web.haptics.scene import HapticStep

    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "seed.tchi")
        rec = Recorder(path, objects=["wall"])
        for k in range(20):
            zero = (0.0, 0.0, 0.0)
            at = (0.0, 0.3, 0.0)
            step = HapticStep(t=k * 1e-3, position=at, proxy=at, desired=zero, rendered=zero,
                              tensions=(0.22,) * 3, feasible=True, in_contact=False)  # fmt: skip
            rec.append(TickState(step=step, lengths=(0.4, 0.6, 1.0), mode="force", gain=1.0))
        rec.close()
        with open(path, "rb") as f:
            return f.read()


RECORDING = _recording_seed()


@FUZZ
@given(rng=st.randoms(), cut=st.integers(0, 4000))
def test_recordings_raise_only_recording_errors(tmp_path, rng, cut):
    data = mutate(RECORDING, rng) if rng.random() < 0.7 else RECORDING[:cut]
    path = tmp_path / "fuzz.tchi"
    path.write_bytes(data)
    with contextlib.suppress(RecordingError):
        read_recording(path).to_csv(tmp_path / "out.csv")
    path.with_name(path.name + ".notes").write_bytes(mutate(b'{"t": 1.0, "kind": "x"}\n', rng))
    assert isinstance(read_notes(path), list)


@pytest.fixture(scope="module")
def store_bytes(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("store") / "seed.sqlite"
    open_store(f"sqlite:///{path}").engine.dispose()
    return path.read_bytes()


@settings(max_examples=int(os.environ.get("TCHI_FUZZ_EXAMPLES", "100")) // 5, deadline=None,
          derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(rng=st.randoms(), how=st.sampled_from(["bytes", "cut", "schema"]))
def test_a_damaged_store_file_raises_only_store_errors(tmp_path, store_bytes, rng, how):
    """A results store handed over as a file (copied from a station, cut by a full disk, its
    schema table edited): opening it gives a StoreError or a working store."""
    import tempfile

    path = Path(tempfile.mkdtemp(dir=tmp_path)) / "fuzz.sqlite"  # no -wal file of a replay
    if how == "bytes":
        path.write_bytes(mutate(store_bytes, rng))
    elif how == "cut":
        path.write_bytes(store_bytes[: rng.randint(0, len(store_bytes))])
    else:
        path.write_bytes(store_bytes)
        con = sqlite3.connect(path)
        tables = [r[0] for r in con.execute("select name from sqlite_master where type='table'")]
        table = rng.choice(tables)
        con.execute(f'drop table "{table}"' if rng.random() < 0.5 else
                    f'delete from "{table}"')  # fmt: skip
        con.commit()
        con.close()
    try:
        store = open_store(f"sqlite:///{path}")
    except StoreError:
        return
    store.engine.dispose()


def test_the_fuzz_seeds_are_what_the_parsers_take(tmp_path):
    """The seeds are valid inputs, so mutations start near the parsers' happy paths."""
    for frame in FRAME_SEEDS:
        decode(frame)
    for text in SCENE_SEEDS:
        path = tmp_path / "seed.toml"
        path.write_text(text)
        load_scene(path)


def test_what_bench_fuzz_found_stays_fixed():
    """Inputs ``bench/fuzz.py`` found (kept in ``tests/data/fuzz``): a store file whose damaged
    text SQLite hands back undecodable."""
    import shutil
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "store.sqlite"
        shutil.copy(ROOT / "tests" / "data" / "fuzz" / "store_bad_text.sqlite", path)
        with pytest.raises(StoreError, match="not a database"):
            open_store(f"sqlite:///{path}")
