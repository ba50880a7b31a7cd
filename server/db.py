"""The console's database: scans, subjects, tokens, sessions, idempotency keys, the audit log,
questionnaire responses and settings (SQLAlchemy 2; SQLite in WAL mode by default, PostgreSQL by ``DATABASE_URL``).

The schema is owned by the Alembic migrations in ``server/migrations``, applied at start
(:func:`migrate`); the tables below mirror them and a test checks that the two agree. Times are
UTC. Recordings live on disk (the episode schema, :mod:`ultradp.data.episode`); a scan row
names its recording.
"""

from __future__ import annotations

from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import JSON, Boolean, DateTime, Float, Integer, String, Text, create_engine, event, select
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

MIGRATIONS = Path(__file__).with_name("migrations")


def utcnow() -> datetime:
    return datetime.now(UTC)


def aware_utc(t: datetime) -> datetime:
    """SQLite returns naive datetimes for timezone-aware columns; they are UTC."""
    return t if t.tzinfo else t.replace(tzinfo=UTC)


def utc_text(t: datetime | None) -> str | None:
    """A stored time as ISO 8601 with its zone (``…+00:00``); None stays None."""
    return aware_utc(t).isoformat() if t is not None else None


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, datetime: DateTime(timezone=True)}


class ScanRow(Base):
    """One scan request and its outcome (docs/api.md's states and end reasons)."""

    __tablename__ = "scans"
    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)  # the listing's cursor
    id: Mapped[str] = mapped_column(String(36), unique=True, index=True)
    state: Mapped[str] = mapped_column(String(16), index=True)
    end_reason: Mapped[str | None] = mapped_column(String(64))
    subject_id: Mapped[str] = mapped_column(String(64), index=True)
    subject: Mapped[dict[str, Any]] = mapped_column()  # the snapshot of the document scanned
    policy: Mapped[str] = mapped_column(String(200), index=True)
    options: Mapped[dict[str, Any]] = mapped_column()
    created_by: Mapped[str] = mapped_column(String(36))  # token id
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()
    software_version: Mapped[str] = mapped_column(String(64))
    checkpoint_hash: Mapped[str | None] = mapped_column(String(128))
    recording: Mapped[str | None] = mapped_column(Text)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    safety_events: Mapped[list[Any]] = mapped_column(default=list)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class SubjectRow(Base):
    """A subject document created through the console (the shipped ones are read from the library)."""

    __tablename__ = "subjects"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    document: Mapped[dict[str, Any]] = mapped_column()
    created_by: Mapped[str] = mapped_column(String(36))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class TokenRow(Base):
    """A bearer token: only its SHA-256 is stored."""

    __tablename__ = "tokens"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    role: Mapped[str] = mapped_column(String(16))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime] = mapped_column()
    revoked_at: Mapped[datetime | None] = mapped_column()


class SessionRow(Base):
    """A browser session opened with a token: the cookie's SHA-256, its token, when it was last
    used (for the idle timeout) and when it ends at the latest."""

    __tablename__ = "sessions"
    cookie_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    token_id: Mapped[str] = mapped_column(String(36), index=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime | None] = mapped_column(default=utcnow)  # None: a session from before 0004
    expires_at: Mapped[datetime] = mapped_column()


class IdempotencyRow(Base):
    """An Idempotency-Key of ``POST /scans``, scoped to the caller (token id), kept 24 h."""

    __tablename__ = "idempotency_keys"
    caller: Mapped[str] = mapped_column(String(36), primary_key=True)
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    body_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    in_flight: Mapped[bool] = mapped_column(Boolean, default=True)
    scan_id: Mapped[str | None] = mapped_column(String(36))


class AuditRow(Base):
    """Who did what: starts, aborts, robot stops and resets, safety changes, exports, sign-ins."""

    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    at: Mapped[datetime] = mapped_column(default=utcnow)
    actor: Mapped[str | None] = mapped_column(String(36))  # token id; None for the server itself
    role: Mapped[str | None] = mapped_column(String(16))
    action: Mapped[str] = mapped_column(String(32), index=True)
    target: Mapped[str | None] = mapped_column(String(200))
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)


class QuestionnaireRow(Base):
    """A comfort questionnaire answered after a scan (a FHIR QuestionnaireResponse, validated)."""

    __tablename__ = "questionnaire_responses"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    scan_id: Mapped[str] = mapped_column(String(36), index=True)
    subject_id: Mapped[str] = mapped_column(String(64), index=True)
    policy: Mapped[str] = mapped_column(String(200), index=True)  # the scan's, for the summaries
    answers: Mapped[dict[str, Any]] = mapped_column()  # linkId → value
    resource: Mapped[dict[str, Any]] = mapped_column()  # the QuestionnaireResponse as stored (id, meta)
    created_by: Mapped[str] = mapped_column(String(36))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class RatingSessionRow(Base):
    """A rater's blinded rating session: replays under random ids, policies revealed at close."""

    __tablename__ = "rating_sessions"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # random, unrelated to any scan
    rater: Mapped[str] = mapped_column(String(36), index=True)  # token id
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[datetime | None] = mapped_column()


class RatingItemRow(Base):
    """One replay of a rating session: its random id, the scan behind it (hidden until the
    session closes) and the rater's score (0–10)."""

    __tablename__ = "rating_items"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # random, unrelated to the scan
    session_id: Mapped[str] = mapped_column(String(36), index=True)
    position: Mapped[int] = mapped_column(Integer)  # the shuffled order shown to the rater
    scan_id: Mapped[str] = mapped_column(String(36))
    policy: Mapped[str] = mapped_column(String(200), index=True)
    checkpoint_hash: Mapped[str | None] = mapped_column(String(128))
    score: Mapped[int | None] = mapped_column(Integer)
    comment: Mapped[str | None] = mapped_column(Text)
    scored_at: Mapped[datetime | None] = mapped_column()


class SettingRow(Base):
    """Server state that must survive a restart: the safety limits in force, the robot's latch."""

    __tablename__ = "settings"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[dict[str, Any]] = mapped_column()
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL, foreign keys and a busy timeout on every connection."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(connection, _record):  # pragma: no cover - run by SQLAlchemy
            cursor = connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        return engine
    return create_engine(url, pool_pre_ping=True)


def migrate(url: str) -> None:
    """Apply every Alembic migration to the database at ``url`` (idempotent)."""
    from alembic import command
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["url"] = url
    command.upgrade(config, "head")


class Database:
    """The engine and a session factory; ``with db.session() as s:`` commits or rolls back."""

    def __init__(self, url: str):
        self.url = url
        self.engine = make_engine(url)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self):
        session: Session = self._sessions()
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise
        finally:
            session.close()

    def ping(self) -> None:
        with self.session() as s:
            s.execute(select(1))

    def audit(self, action: str, actor: str | None, role: str | None, target: str | None = None, **detail: Any) -> None:
        with self.session() as s:
            s.add(AuditRow(action=action, actor=actor, role=role, target=target, detail=detail))

    def get_setting(self, key: str) -> dict[str, Any] | None:
        with self.session() as s:
            row = s.get(SettingRow, key)
            return row.value if row else None

    def put_setting(self, key: str, value: dict[str, Any]) -> None:
        with self.session() as s:
            row = s.get(SettingRow, key)
            if row is None:
                s.add(SettingRow(key=key, value=value))
            else:
                row.value, row.updated_at = value, utcnow()
