"""The results store: students, sessions and trials, diagnostic exams, cases' expert references
and follow sessions, in SQLite (default) or PostgreSQL.

`open_store(url)` opens (and creates or migrates) a store: None means one SQLite file in the
user's data directory (`default_url`), in WAL mode so that readers never block the writer; any
SQLAlchemy URL otherwise, so that the stations of a lab write to one PostgreSQL server
(``postgresql://user@host/db``, through psycopg 3). The schema is in ``docs/training-store.md``;
its version is kept in the ``meta`` table and `MIGRATIONS` bring an older store up to date.

Nothing is lost: each answered trial is committed on its own (a session killed half-way keeps
what was answered), and writers on several stations at once each get their own rows.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import sqlalchemy as sa
import sqlalchemy.event
import sqlalchemy.exc
from sqlalchemy.engine import Connection, Engine

from tchi_web.core import TchiError
from tchi_web.haptics.findings import Finding
from tchi_web.training.exam import ExamResult, Mark
from tchi_web.training.results import SessionResult, TrialResult
from tchi_web.training.technique import FollowResult

__all__ = [
    "MIGRATIONS",
    "SCHEMA_VERSION",
    "ExamRow",
    "ReferenceRow",
    "SessionRow",
    "Store",
    "StoreError",
    "StudentRow",
    "TechniqueRow",
    "default_url",
    "open_store",
]

SCHEMA_VERSION = 5
TECHNIQUE_KEYS = ("force_p50_n", "press_speed_m_s", "near_sites_share")
"""The technique figures kept over time (`TechniqueRow`)."""
"""The schema this code writes; `MIGRATIONS` bring older stores to it."""


def _add_fingers(conn: Connection) -> None:
    """Version 2: each trial's per-finger figures (JSON, "{}" with one finger)."""
    conn.execute(sa.text("ALTER TABLE trials ADD COLUMN fingers TEXT NOT NULL DEFAULT '{}'"))


def _add_exams(conn: Connection) -> None:
    """Version 3: the diagnostic exams (the ``exams`` table)."""
    exams.create(conn, checkfirst=True)


def _add_references(conn: Connection) -> None:
    """Version 4: each case's expert reference (the ``case_references`` table)."""
    case_references.create(conn, checkfirst=True)


def _add_technique(conn: Connection) -> None:
    """Version 5: each trial's and exam's technique, an exam's comparison with its case's
    reference (JSON, "{}" before), and the follow sessions (the ``follows`` table). The exams
    table may be new already (made by version 3's step, with these columns)."""
    for table, column in (("trials", "technique"), ("exams", "technique"), ("exams", "comparison")):
        if column not in {c["name"] for c in sa.inspect(conn).get_columns(table)}:
            conn.execute(
                sa.text(f"ALTER TABLE {table} ADD COLUMN {column} TEXT NOT NULL DEFAULT '{{}}'")
            )
    follows.create(conn, checkfirst=True)


MIGRATIONS: dict[int, Callable[[Connection], None]] = {
    2: _add_fingers,
    3: _add_exams,
    4: _add_references,
    5: _add_technique,
}
"""version -> the step that takes a store from version - 1 to it."""


class StoreError(TchiError):
    """The store cannot be opened or used (bad URL, unreachable server, newer schema)."""


metadata = sa.MetaData()
meta = sa.Table(
    "meta",
    metadata,
    sa.Column("key", sa.String(64), primary_key=True),
    sa.Column("value", sa.String(256), nullable=False),
)
students = sa.Table(
    "students",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("name", sa.String(200), nullable=False, unique=True),
    sa.Column("created", sa.Float, nullable=False),
)
sessions = sa.Table(
    "sessions",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("student_id", sa.Integer, sa.ForeignKey("students.id"), nullable=False, index=True),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("method", sa.String(16), nullable=False),
    sa.Column("station", sa.String(200), nullable=False),
    sa.Column("started", sa.Float, nullable=False),
    sa.Column("finished", sa.Float),
    sa.Column("weber", sa.Float),
    sa.Column("weber_low", sa.Float),
    sa.Column("weber_high", sa.Float),
    sa.Column("accuracy", sa.Float),
    sa.Column("mean_time_s", sa.Float),
)
trials = sa.Table(
    "trials",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("session_id", sa.Integer, sa.ForeignKey("sessions.id"), nullable=False, index=True),
    sa.Column("number", sa.Integer, nullable=False),
    sa.Column("site", sa.String(32), nullable=False),
    sa.Column("difference", sa.Float, nullable=False),
    sa.Column("answer", sa.String(32), nullable=False),
    sa.Column("correct", sa.Boolean, nullable=False),
    sa.Column("time_s", sa.Float, nullable=False),
    sa.Column("path_m", sa.Float, nullable=False),
    sa.Column("peak_force_n", sa.Float, nullable=False),
    sa.Column("mean_force_n", sa.Float, nullable=False),
    sa.Column("touched", sa.Text, nullable=False),
    sa.Column("fingers", sa.Text, nullable=False, server_default="{}"),
    sa.Column("started", sa.Float, nullable=False),
    sa.Column("technique", sa.Text, nullable=False, server_default="{}"),
    sa.UniqueConstraint("session_id", "number"),
)
exams = sa.Table(
    "exams",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("student_id", sa.Integer, sa.ForeignKey("students.id"), nullable=False, index=True),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("case_title", sa.String(400), nullable=False),
    sa.Column("case_path", sa.Text, nullable=False),
    sa.Column("station", sa.String(200), nullable=False),
    sa.Column("started", sa.Float, nullable=False),
    sa.Column("time_s", sa.Float, nullable=False),
    sa.Column("sensitivity", sa.Float),
    sa.Column("specificity", sa.Float),
    sa.Column("localisation_segments", sa.Float),
    sa.Column("coverage", sa.Float, nullable=False),
    sa.Column("systematic", sa.Float),
    sa.Column("peak_force_n", sa.Float, nullable=False),
    sa.Column("median_force_n", sa.Float),
    sa.Column("force_p10_n", sa.Float),
    sa.Column("force_p90_n", sa.Float),
    sa.Column("overpressures", sa.Integer, nullable=False),
    sa.Column("dwell", sa.Text, nullable=False, server_default="{}"),
    sa.Column("findings", sa.Text, nullable=False),
    sa.Column("marks", sa.Text, nullable=False),
    sa.Column("confusion", sa.Text, nullable=False),
    sa.Column("search_order", sa.Text, nullable=False),
    sa.Column("technique", sa.Text, nullable=False, server_default="{}"),
    sa.Column("comparison", sa.Text, nullable=False, server_default="{}"),
)
follows = sa.Table(
    "follows",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("student_id", sa.Integer, sa.ForeignKey("students.id"), nullable=False, index=True),
    sa.Column("case_name", sa.String(400), nullable=False),
    sa.Column("station", sa.String(200), nullable=False),
    sa.Column("started", sa.Float, nullable=False),
    sa.Column("duration_s", sa.Float, nullable=False),
    sa.Column("gain_n_per_m", sa.Float, nullable=False),
    sa.Column("pace", sa.String(16), nullable=False),
    sa.Column("guidance_share", sa.Float),
    sa.Column("technique", sa.Text, nullable=False),
    sa.Column("comparison", sa.Text, nullable=False),
)
case_references = sa.Table(
    "case_references",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("case_name", sa.String(400), nullable=False, unique=True),
    sa.Column("recording", sa.Text, nullable=False),
    sa.Column("fingers", sa.Text, nullable=False),
    sa.Column("duration_s", sa.Float, nullable=False),
    sa.Column("marked_by", sa.String(200), nullable=False),
    sa.Column("station", sa.String(200), nullable=False),
    sa.Column("created", sa.Float, nullable=False),
)


def default_url() -> str:
    """SQLite in ``$TCHI_WEB_DATA`` (else ``$XDG_DATA_HOME/tchi-web``, else
    ``~/.local/share/tchi-web``): ``training.db``."""
    folder = os.environ.get("TCHI_WEB_DATA")
    if not folder:
        base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
        folder = str(Path(base) / "tchi-web")
    return f"sqlite:///{Path(folder) / 'training.db'}"


@dataclass(frozen=True)
class StudentRow:
    """One line of the class table: sessions, latest Weber fraction (fraction, None before a
    scored session), accuracy (fraction of all trials correct), mean detection time, s."""

    student: str
    sessions: int
    trials: int
    latest_weber: float | None
    accuracy: float | None
    mean_time_s: float | None


@dataclass(frozen=True)
class SessionRow:
    """One session of a student, for the learning curves (fractions and s; None when not
    scored, e.g. a session stopped before its end)."""

    id: int
    kind: str
    method: str
    started: float
    finished: float | None
    weber: float | None
    weber_low: float | None
    weber_high: float | None
    accuracy: float | None
    mean_time_s: float | None
    trials: int


@dataclass(frozen=True)
class ExamRow:
    """One stored diagnostic exam (shares 0..1, forces N, time s; None where `ExamScore` has
    None): what the dashboard and the course's standing read."""

    id: int
    student: str
    kind: str
    case_title: str
    case_path: str
    started: float
    time_s: float
    sensitivity: float | None
    specificity: float | None
    localisation_segments: float | None
    coverage: float
    systematic: float | None
    peak_force_n: float
    median_force_n: float | None
    force_p10_n: float | None
    force_p90_n: float | None
    overpressures: int
    dwell_s: dict[str, float]
    findings: tuple[Finding, ...]
    marks: tuple[Mark, ...]
    missed: tuple[Finding, ...]
    technique: dict[str, Any] = dataclasses.field(default_factory=dict)
    comparison: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class ReferenceRow:
    """A case's expert reference: the case file's name, the recording (a path), its fingers
    (device names), its length (s), who marked it, where and when (s since the epoch)."""

    case_name: str
    recording: str
    fingers: tuple[str, ...]
    duration_s: float
    marked_by: str
    station: str
    created: float


@dataclass(frozen=True)
class TechniqueRow:
    """One session's technique, for the figures over time: whose, what (a compliance
    session's kind, "exam" or "follow"), when (s since the epoch); the median press force (N)
    and the mean pressing speed (m/s) and near-site share (0..1) (a compliance session: the
    median over its trials); against a reference (an exam or a follow session, None otherwise):
    the coverage of the expert's points and the force error relative to the expert's peak."""

    student: str
    what: str
    started: float
    force_p50_n: float | None
    press_speed_m_s: float | None
    near_sites_share: float | None
    coverage: float | None = None
    force_error_relative: float | None = None


def _median(values: list) -> float | None:
    known = sorted(v for v in values if v is not None)
    if not known:
        return None
    mid = len(known) // 2
    return known[mid] if len(known) % 2 else 0.5 * (known[mid - 1] + known[mid])


class Store:
    """A results store on one SQLAlchemy engine (see `open_store`)."""

    def __init__(self, engine: Engine, *, station: str = ""):
        self.engine = engine
        self.station = station or os.uname().nodename

    @property
    def url(self) -> str:
        return self.engine.url.render_as_string(hide_password=True)

    def close(self) -> None:
        self.engine.dispose()

    # ------------------------------------------------------------------ writing
    def student_id(self, name: str, conn: Connection) -> int:
        """The id of student ``name``, created on first use (safe with concurrent stations)."""
        row = conn.execute(sa.select(students.c.id).where(students.c.name == name)).first()
        if row is not None:
            return int(row[0])
        try:
            with conn.begin_nested():
                result = conn.execute(students.insert().values(name=name, created=time.time()))
                return int(result.inserted_primary_key[0])  # type: ignore[index]
        except sqlalchemy.exc.IntegrityError:  # another station created it meanwhile
            row = conn.execute(sa.select(students.c.id).where(students.c.name == name)).first()
            assert row is not None
            return int(row[0])

    def start_session(self, student: str, kind: str, method: str) -> int:
        """A new session of ``student``; returns its id."""
        with self.engine.begin() as conn:
            sid = self.student_id(student, conn)
            result = conn.execute(
                sessions.insert().values(
                    student_id=sid,
                    kind=kind,
                    method=method,
                    station=self.station,
                    started=time.time(),
                )
            )
            return int(result.inserted_primary_key[0])  # type: ignore[index]

    def add_trial(self, session_id: int, trial: TrialResult) -> None:
        """Write one answered trial (committed at once)."""
        with self.engine.begin() as conn:
            conn.execute(
                trials.insert().values(
                    session_id=session_id,
                    number=trial.number,
                    site=trial.site,
                    difference=trial.difference,
                    answer=trial.answer,
                    correct=trial.correct,
                    time_s=trial.time_s,
                    path_m=trial.path_m,
                    peak_force_n=trial.peak_force_n,
                    mean_force_n=trial.mean_force_n,
                    touched=json.dumps(trial.touched, sort_keys=True),
                    fingers=json.dumps(trial.fingers, sort_keys=True),
                    started=trial.started,
                    technique=json.dumps(trial.technique, sort_keys=True),
                )
            )

    def finish_session(self, session_id: int, result: SessionResult) -> None:
        """Score a session."""
        low, high = result.weber_ci or (None, None)
        with self.engine.begin() as conn:
            conn.execute(
                sessions.update()
                .where(sessions.c.id == session_id)
                .values(
                    finished=time.time(),
                    weber=result.weber_fraction,
                    weber_low=low,
                    weber_high=high,
                    accuracy=result.accuracy,
                    mean_time_s=result.mean_time_s,
                )
            )

    def add_exam(self, result: ExamResult) -> ExamResult:
        """Write a submitted exam (committed at once); returns it with its ``exam_id``."""
        s = result.score
        with self.engine.begin() as conn:
            sid = self.student_id(result.student, conn)
            row = conn.execute(
                exams.insert().values(
                    student_id=sid,
                    kind=result.kind,
                    case_title=result.case,
                    case_path=result.case_path,
                    station=self.station,
                    started=result.started,
                    time_s=s.time_s,
                    sensitivity=s.sensitivity,
                    specificity=s.specificity,
                    localisation_segments=s.localisation_segments,
                    coverage=s.coverage,
                    systematic=s.systematic,
                    peak_force_n=s.peak_force_n,
                    median_force_n=s.median_force_n,
                    force_p10_n=s.force_p10_n,
                    force_p90_n=s.force_p90_n,
                    overpressures=s.overpressures,
                    dwell=json.dumps(s.dwell_s, sort_keys=True),
                    findings=json.dumps([dataclasses.asdict(f) for f in result.findings]),
                    marks=json.dumps([dataclasses.asdict(m) for m in result.marks]),
                    confusion=json.dumps(s.confusion, sort_keys=True),
                    search_order=json.dumps(s.order),
                    technique=json.dumps(result.technique, sort_keys=True),
                    comparison=json.dumps(result.comparison, sort_keys=True),
                )
            )
            return dataclasses.replace(result, exam_id=int(row.inserted_primary_key[0]))  # type: ignore[index]

    def set_comparison(self, exam_id: int, comparison: dict[str, Any]) -> None:
        """Keep an exam's comparison with its case's reference (`Comparison.figures`)."""
        with self.engine.begin() as conn:
            done = conn.execute(
                exams.update()
                .where(exams.c.id == exam_id)
                .values(comparison=json.dumps(comparison, sort_keys=True))
            )
            if done.rowcount == 0:
                raise StoreError(f"no exam {exam_id} in the store")

    def add_follow(self, result: FollowResult) -> None:
        """Write one follow session (committed at once)."""
        with self.engine.begin() as conn:
            conn.execute(
                follows.insert().values(
                    student_id=self.student_id(result.student, conn),
                    case_name=result.case_name,
                    station=self.station,
                    started=result.started,
                    duration_s=result.duration_s,
                    gain_n_per_m=result.gain_n_per_m,
                    pace=result.pace,
                    guidance_share=result.guidance_share,
                    technique=json.dumps(result.technique, sort_keys=True),
                    comparison=json.dumps(result.comparison, sort_keys=True),
                )
            )

    def follows_of(
        self, student: str | None = None, case_name: str | None = None
    ) -> list[FollowResult]:
        """The stored follow sessions (of one student, of one case, or all), oldest first."""
        query = (
            sa.select(students.c.name.label("student"), follows)
            .join(students, students.c.id == follows.c.student_id)
            .order_by(follows.c.started, follows.c.id)
        )
        if student is not None:
            query = query.where(students.c.name == student)
        if case_name is not None:
            query = query.where(follows.c.case_name == case_name)
        with self.engine.connect() as conn:
            return [_follow(row) for row in conn.execute(query).mappings()]

    def set_reference(
        self,
        case_name: str,
        recording: str,
        *,
        fingers: tuple[str, ...],
        duration_s: float,
        marked_by: str = "",
    ) -> None:
        """Make ``recording`` the expert reference of the case ``case_name`` (its file's name),
        in place of any before it."""
        values = {
            "recording": str(recording),
            "fingers": json.dumps(list(fingers)),
            "duration_s": float(duration_s),
            "marked_by": marked_by,
            "station": self.station,
            "created": time.time(),
        }
        with self.engine.begin() as conn:
            where = case_references.c.case_name == case_name
            if conn.execute(sa.select(case_references.c.id).where(where)).first():
                conn.execute(case_references.update().where(where).values(**values))
            else:
                conn.execute(case_references.insert().values(case_name=case_name, **values))

    def reference_of(self, case_name: str) -> ReferenceRow | None:
        """The case's reference, or None."""
        with self.engine.connect() as conn:
            row = (
                conn.execute(
                    case_references.select().where(case_references.c.case_name == case_name)
                )
                .mappings()
                .first()
            )
        return None if row is None else _reference(row)

    def references(self) -> list[ReferenceRow]:
        """Every case's reference, by case name."""
        query = case_references.select().order_by(case_references.c.case_name)
        with self.engine.connect() as conn:
            return [_reference(r) for r in conn.execute(query).mappings()]

    def delete_student(self, name: str) -> int:
        """Delete a student and all their sessions, trials and exams; returns the trials
        deleted."""
        with self.engine.begin() as conn:
            row = conn.execute(sa.select(students.c.id).where(students.c.name == name)).first()
            if row is None:
                raise StoreError(f"no student {name!r} in the store")
            own = sa.select(sessions.c.id).where(sessions.c.student_id == row[0])
            n = conn.execute(trials.delete().where(trials.c.session_id.in_(own))).rowcount
            conn.execute(sessions.delete().where(sessions.c.student_id == row[0]))
            conn.execute(exams.delete().where(exams.c.student_id == row[0]))
            conn.execute(follows.delete().where(follows.c.student_id == row[0]))
            conn.execute(students.delete().where(students.c.id == row[0]))
            return int(n)

    # ------------------------------------------------------------------ reading
    def students(self) -> list[str]:
        with self.engine.connect() as conn:
            return list(
                conn.execute(sa.select(students.c.name).order_by(students.c.name)).scalars()
            )

    def class_table(self) -> list[StudentRow]:
        """Every student: sessions, trials, latest Weber fraction, accuracy, mean time."""
        per_trial = (
            sa.select(
                sessions.c.student_id.label("sid"),
                sa.func.count(trials.c.id).label("n"),
                sa.func.avg(sa.case((trials.c.correct, 1.0), else_=0.0)).label("accuracy"),
                sa.func.avg(trials.c.time_s).label("time"),
            )
            .join(trials, trials.c.session_id == sessions.c.id)
            .group_by(sessions.c.student_id)
            .subquery()
        )
        per_session = (
            sa.select(sessions.c.student_id.label("sid"), sa.func.count().label("n"))
            .group_by(sessions.c.student_id)
            .subquery()
        )
        ranked = sa.select(
            sessions.c.student_id.label("sid"),
            sessions.c.weber,
            sa.func.row_number()
            .over(partition_by=sessions.c.student_id, order_by=sessions.c.started.desc())
            .label("k"),
        ).where(sessions.c.weber.is_not(None))
        latest = ranked.subquery()
        query = (
            sa.select(
                students.c.name,
                sa.func.coalesce(per_session.c.n, 0),
                sa.func.coalesce(per_trial.c.n, 0),
                latest.c.weber,
                per_trial.c.accuracy,
                per_trial.c.time,
            )
            .outerjoin(per_session, per_session.c.sid == students.c.id)
            .outerjoin(per_trial, per_trial.c.sid == students.c.id)
            .outerjoin(latest, (latest.c.sid == students.c.id) & (latest.c.k == 1))
            .order_by(students.c.name)
        )
        with self.engine.connect() as conn:
            return [StudentRow(*row) for row in conn.execute(query)]

    def sessions_of(self, student: str) -> list[SessionRow]:
        """A student's sessions, oldest first (with their trial counts)."""
        n = (
            sa.select(trials.c.session_id, sa.func.count().label("n"))
            .group_by(trials.c.session_id)
            .subquery()
        )
        query = (
            sa.select(
                sessions.c.id,
                sessions.c.kind,
                sessions.c.method,
                sessions.c.started,
                sessions.c.finished,
                sessions.c.weber,
                sessions.c.weber_low,
                sessions.c.weber_high,
                sessions.c.accuracy,
                sessions.c.mean_time_s,
                sa.func.coalesce(n.c.n, 0),
            )
            .join(students, students.c.id == sessions.c.student_id)
            .outerjoin(n, n.c.session_id == sessions.c.id)
            .where(students.c.name == student)
            .order_by(sessions.c.started, sessions.c.id)
        )
        with self.engine.connect() as conn:
            return [SessionRow(*row) for row in conn.execute(query)]

    def trials_of(self, session_id: int) -> list[TrialResult]:
        """A session's answered trials, in order."""
        query = trials.select().where(trials.c.session_id == session_id).order_by(trials.c.number)
        with self.engine.connect() as conn:
            return [_trial(row) for row in conn.execute(query).mappings()]

    def exams_of(self, student: str | None = None) -> list[ExamRow]:
        """The stored exams (of one student, or all), oldest first."""
        query = (
            sa.select(students.c.name.label("student"), exams)
            .join(students, students.c.id == exams.c.student_id)
            .order_by(exams.c.started, exams.c.id)
        )
        if student is not None:
            query = query.where(students.c.name == student)
        with self.engine.connect() as conn:
            return [_exam(row) for row in conn.execute(query).mappings()]

    def technique_over_time(self, student: str | None = None) -> list[TechniqueRow]:
        """Every session's technique (of one student, or all), oldest first: each compliance
        session (the median of its trials' figures; sessions without one left out), each exam
        and each follow session (`TechniqueRow`)."""
        with self.engine.connect() as conn:
            return _technique_rows(conn, student)

    def export_csv(self, student: str | None = None, *, what: str = "trials") -> str:
        """Every trial (``what="trials"``) or every exam (``"exams"``) of one student, or all,
        as CSV: one row each, SI units (an exam's findings, marks, confusion and search order
        as JSON)."""
        if what == "exams":
            return self._export_exams(student)
        if what != "trials":
            raise StoreError(f"export what must be trials or exams, got {what!r}")
        query = (
            sa.select(
                students.c.name.label("student"),
                sessions.c.id.label("session"),
                sessions.c.kind,
                sessions.c.method,
                sessions.c.station,
                *[c for c in trials.c if c.name not in ("id", "session_id")],
            )
            .join(sessions, sessions.c.id == trials.c.session_id)
            .join(students, students.c.id == sessions.c.student_id)
            .order_by(students.c.name, sessions.c.started, trials.c.number)
        )
        return self._csv(query, student)

    def _export_exams(self, student: str | None) -> str:
        query = (
            sa.select(
                students.c.name.label("student"),
                *[c for c in exams.c if c.name != "student_id"],
            )
            .join(students, students.c.id == exams.c.student_id)
            .order_by(students.c.name, exams.c.started, exams.c.id)
        )
        return self._csv(query, student)

    def _csv(self, query, student: str | None) -> str:
        """``query``'s rows (of one student, or all) as CSV with a header row."""
        if student is not None:
            query = query.where(students.c.name == student)
        out = io.StringIO()
        writer = csv.writer(out)
        with self.engine.connect() as conn:
            result = conn.execute(query)
            writer.writerow(result.keys())
            writer.writerows(result)
        return out.getvalue()


def _technique_rows(conn: Connection, student: str | None) -> list[TechniqueRow]:
    """`Store.technique_over_time`'s rows."""
    own = (lambda q: q.where(students.c.name == student)) if student else (lambda q: q)
    trial_rows = sa.select(
        students.c.name, sessions.c.id, sessions.c.kind, sessions.c.started,
        trials.c.technique,
    ).join(sessions, sessions.c.id == trials.c.session_id).join(
        students, students.c.id == sessions.c.student_id
    )  # fmt: skip
    exam_rows = sa.select(
        students.c.name, exams.c.started, exams.c.technique, exams.c.comparison
    ).join(students, students.c.id == exams.c.student_id)
    follow_rows = sa.select(
        students.c.name, follows.c.started, follows.c.technique, follows.c.comparison
    ).join(students, students.c.id == follows.c.student_id)
    out: list[TechniqueRow] = []
    grouped: dict[int, tuple[str, str, float, list[dict]]] = {}
    for row in conn.execute(own(trial_rows)):
        name, sid, kind, started, text = tuple(row)
        figures = json.loads(text)
        if figures:
            grouped.setdefault(sid, (name, kind, started, []))[3].append(figures)
    for name, kind, started, rows in grouped.values():
        out.append(
            TechniqueRow(
                name,
                kind,
                started,
                *(_median([r.get(k) for r in rows]) for k in TECHNIQUE_KEYS),
            )
        )
    for what, query in (("exam", exam_rows), ("follow", follow_rows)):
        for row in conn.execute(own(query)):
            name, started, text, compared = tuple(row)
            figures, against = json.loads(text), json.loads(compared)
            if not figures and not against:
                continue
            out.append(
                TechniqueRow(
                    name,
                    what,
                    started,
                    *(figures.get(k) for k in TECHNIQUE_KEYS),
                    coverage=against.get("coverage"),
                    force_error_relative=against.get("force_error_relative"),
                )
            )
    return sorted(out, key=lambda r: (r.started, r.student))


def _reference(row) -> ReferenceRow:
    return ReferenceRow(
        case_name=row["case_name"],
        recording=row["recording"],
        fingers=tuple(json.loads(row["fingers"])),
        duration_s=row["duration_s"],
        marked_by=row["marked_by"],
        station=row["station"],
        created=row["created"],
    )


def _exam(row) -> ExamRow:
    findings = tuple(Finding(**f) for f in json.loads(row["findings"]))
    marks = tuple(Mark(**m) for m in json.loads(row["marks"]))
    marked = {(m.segment, m.side, m.kind) for m in marks}
    return ExamRow(
        id=row["id"],
        student=row["student"],
        kind=row["kind"],
        case_title=row["case_title"],
        case_path=row["case_path"],
        started=row["started"],
        time_s=row["time_s"],
        sensitivity=row["sensitivity"],
        specificity=row["specificity"],
        localisation_segments=row["localisation_segments"],
        coverage=row["coverage"],
        systematic=row["systematic"],
        peak_force_n=row["peak_force_n"],
        median_force_n=row["median_force_n"],
        force_p10_n=row["force_p10_n"],
        force_p90_n=row["force_p90_n"],
        overpressures=row["overpressures"],
        dwell_s=json.loads(row["dwell"]),
        findings=findings,
        marks=marks,
        missed=tuple(f for f in findings if (f.segment, f.side, f.kind) not in marked),
        technique=json.loads(row["technique"]),
        comparison=json.loads(row["comparison"]),
    )


def _follow(row) -> FollowResult:
    return FollowResult(
        student=row["student"],
        case_name=row["case_name"],
        started=row["started"],
        duration_s=row["duration_s"],
        gain_n_per_m=row["gain_n_per_m"],
        pace=row["pace"],
        guidance_share=row["guidance_share"],
        technique=json.loads(row["technique"]),
        comparison=json.loads(row["comparison"]),
    )


def _trial(row) -> TrialResult:
    return TrialResult(
        number=row["number"],
        site=row["site"],
        difference=row["difference"],
        started=row["started"],
        answer=row["answer"],
        correct=bool(row["correct"]),
        time_s=row["time_s"],
        path_m=row["path_m"],
        peak_force_n=row["peak_force_n"],
        mean_force_n=row["mean_force_n"],
        touched=json.loads(row["touched"]),
        fingers=json.loads(row["fingers"]),
        technique=json.loads(row["technique"]),
    )


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.close()


def open_store(url: str | None = None, *, station: str = "") -> Store:
    """Open the store at ``url`` (an SQLAlchemy URL; None: `default_url`), creating its
    tables on first use and migrating an older schema.

    Raises:
        StoreError: a bad URL, a server that does not answer, or a schema newer than this code.
    """
    url = url or default_url()
    if url.startswith(("postgresql://", "postgres://")):
        url = "postgresql+psycopg://" + url.split("://", 1)[1]
    try:
        parsed = sa.make_url(url)
    except sqlalchemy.exc.ArgumentError:
        raise StoreError(f"store URL {url!r} is not an SQLAlchemy URL") from None
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        Path(parsed.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    try:
        engine = sa.create_engine(parsed, pool_pre_ping=True)
    except (sqlalchemy.exc.ArgumentError, ImportError) as exc:
        raise StoreError(f"store URL {url!r}: {exc}") from None
    if engine.dialect.name == "sqlite":
        sqlalchemy.event.listen(engine, "connect", _sqlite_pragmas)
    where = parsed.render_as_string(hide_password=True)
    try:
        _migrate(engine)
    except sqlalchemy.exc.DatabaseError as exc:  # no server, or a file that is no database
        engine.dispose()
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
        raise StoreError(f"store {where}: {reason}") from None
    except UnicodeDecodeError:  # a damaged file's text that SQLite hands back
        engine.dispose()
        raise StoreError(f"store {where}: file is not a database (damaged text)") from None
    except StoreError as exc:
        engine.dispose()
        raise StoreError(f"store {where}: {exc}") from None
    return Store(engine, station=station)


def _migrate(engine: Engine) -> None:
    with engine.begin() as conn:
        if not sa.inspect(conn).has_table("meta"):
            metadata.create_all(conn)
            conn.execute(meta.insert().values(key="schema_version", value=str(SCHEMA_VERSION)))
            return
        row = conn.execute(sa.select(meta.c.value).where(meta.c.key == "schema_version")).first()
        try:
            version = int(row[0]) if row else -1
        except (TypeError, ValueError):
            version = -1
        if version < 1:
            raise StoreError(
                "the store's schema version is missing or damaged: not a tchi-web store, or a "
                "damaged one"
            )
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"the store's schema is version {version}, newer than this tchi-web's "
                f"({SCHEMA_VERSION}): upgrade tchi-web"
            )
        for v in range(version + 1, SCHEMA_VERSION + 1):
            MIGRATIONS[v](conn)
            conn.execute(meta.update().where(meta.c.key == "schema_version").values(value=str(v)))
        metadata.create_all(conn)  # a table lost from a copied file comes back, empty
