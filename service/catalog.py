"""The job catalog: users, jobs and sweeps in a SQL database through SQLAlchemy (SQLite by default,
PostgreSQL by URL). The HDF5 file stays the source of truth for results; the catalog indexes a few
spec fields and summary metrics as columns so that designers can filter and sort across jobs."""
import datetime as dt
import hashlib
import secrets
import sqlite3
import time
import uuid

from sqlalchemy import (JSON, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text, TypeDecorator,
                        UniqueConstraint, create_engine, event, inspect, select, text, update)
from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship, sessionmaker

STATUSES = ("accepted", "running", "successful", "failed", "dismissed")
ACTIVE = ("accepted", "running")

#: Summary metrics indexed as columns (name in the summary -> column), filterable as metric ranges.
METRICS = ("settled_svf", "unloaded_svf", "threshold_svf", "van_wyk_n", "max_pressure_pa", "final_svf",
           "final_contacts_per_fibre", "deposited_contacts_per_fibre", "final_sphere_contacts_per_fibre",
           "deposited_sphere_contacts_per_fibre")
#: Spec fields indexed as columns, filterable by value or range.
SPEC_FIELDS = ("fibre_count", "fibre_length_m", "spheres", "friction", "adhesion")


#: What SQLAlchemy raises where the catalog's database cannot be reached (restarting, the network
#: down, SQLite locked past its busy timeout): the API answers 503 (service.app), a running job's
#: progress report is skipped and its outcome tried again (worker.execute).
UNREACHABLE = (OperationalError, InterfaceError)


def first_line(err):
    """An error's first line, for a message of one line (its type's name where it has no text)."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def now():
    return dt.datetime.now(dt.timezone.utc)


class UTCDateTime(TypeDecorator):
    """A moment in time, stored and read back in UTC on every database.

    ``DateTime(timezone=True)`` keeps the offset on PostgreSQL, but SQLite has no time zone type: it
    stores a value's clock reading whatever its offset, and reads back a naive datetime. So on SQLite
    (the embedded default) GET /jobs/{id} wrote times without an offset where POST wrote "+00:00",
    and ``created_after=...T08:40+01:00`` was compared as 08:40 UTC, an hour late. Here a value is
    turned to UTC before it is written or compared (a naive one is taken as UTC, as the API says), and
    every value read is UTC."""

    impl = DateTime(timezone=True)
    cache_ok = True

    @staticmethod
    def _utc(value):
        if value is None:
            return None
        return value.replace(tzinfo=dt.timezone.utc) if value.tzinfo is None else value.astimezone(dt.timezone.utc)

    def process_bind_param(self, value, dialect):
        return self._utc(value)

    def process_result_value(self, value, dialect):
        return self._utc(value)


def _run_key_of_row(context):
    """A new job row's ``run_key``, from the spec it is inserted with."""
    from engine.progress import run_key

    spec = context.get_current_parameters().get("spec")
    return run_key(spec) if isinstance(spec, dict) else None


def hash_token(token):
    return hashlib.sha256(token.encode()).hexdigest()


class Base(DeclarativeBase):
    pass


class User(Base):
    __tablename__ = "users"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    created: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=now)


class Sweep(Base):
    __tablename__ = "sweeps"
    # An index, not a table constraint: upgrade_schema makes it on a catalog made before the key.
    __table_args__ = (Index("ix_sweeps_owner_idempotency_key", "owner_id", "idempotency_key", unique=True),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: uuid.uuid4().hex)
    owner_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    parameters: Mapped[dict] = mapped_column(JSON)
    created: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=now)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: SHA-256 of the request the key was first sent with (service.app.request_fingerprint).
    request_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (UniqueConstraint("owner_id", "idempotency_key"),)
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=lambda: uuid.uuid4().hex)
    owner_id: Mapped[int] = mapped_column(ForeignKey("users.id"), index=True)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: SHA-256 of the request a key was sent with (service.app.request_fingerprint): a key sent again
    #: with another request is refused, not answered with this job. Added 2026-12-25; NULL for the jobs
    #: submitted before, whose replays are answered as they were.
    request_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    sweep_id: Mapped[str | None] = mapped_column(ForeignKey("sweeps.id"), nullable=True, index=True)
    sweep_values: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    spec: Mapped[dict] = mapped_column(JSON)
    #: engine.progress.run_key of the spec: the jobs that computed the same steps, by one indexed query
    #: (worker.execute.latest_same_run). Set from the spec whenever a row is inserted; catalogs made
    #: before 2026-12-22 get it for their jobs from ``upgrade_schema``.
    run_key: Mapped[str | None] = mapped_column(String(64), nullable=True, index=True, default=_run_key_of_row)
    #: The job whose records an earlier attempt of this job read its progress by (its id; "" for none,
    #: equal shares), so that every attempt reads it the same way; None before the first attempt.
    progress_read_by: Mapped[str | None] = mapped_column(String(32), nullable=True)
    #: The tags as given, in order, for the job's document; ``tag_rows`` indexes them for filtering.
    tags: Mapped[list] = mapped_column(JSON, default=list)
    tag_rows: Mapped[list["JobTag"]] = relationship(cascade="all, delete-orphan")
    status: Mapped[str] = mapped_column(String(16), default="accepted", index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str | None] = mapped_column(String(200), nullable=True)
    message: Mapped[str | None] = mapped_column(Text, nullable=True)
    eta_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=now, index=True)
    started: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    updated: Mapped[dt.datetime] = mapped_column(UTCDateTime, default=now)
    result_path: Mapped[str | None] = mapped_column(Text, nullable=True)
    result_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    result_bytes: Mapped[int | None] = mapped_column(Integer, nullable=True)
    summary: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    # Indexed spec fields.
    fibre_count: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    fibre_length_m: Mapped[float | None] = mapped_column(Float, nullable=True, index=True)
    spheres: Mapped[int | None] = mapped_column(Integer, nullable=True)
    friction: Mapped[float | None] = mapped_column(Float, nullable=True)
    adhesion: Mapped[bool] = mapped_column(Boolean, default=False)
    # Indexed summary metrics.
    settled_svf: Mapped[float | None] = mapped_column(Float, nullable=True)
    unloaded_svf: Mapped[float | None] = mapped_column(Float, nullable=True, index=True)
    threshold_svf: Mapped[float | None] = mapped_column(Float, nullable=True)
    van_wyk_n: Mapped[float | None] = mapped_column(Float, nullable=True)
    max_pressure_pa: Mapped[float | None] = mapped_column(Float, nullable=True)
    final_svf: Mapped[float | None] = mapped_column(Float, nullable=True)
    final_contacts_per_fibre: Mapped[float | None] = mapped_column(Float, nullable=True)
    deposited_contacts_per_fibre: Mapped[float | None] = mapped_column(Float, nullable=True)
    # Added 2026-12-14: touching sphere pairs per fibre, the count the thesis' figures appear to use.
    # Catalogs made before get them from ``upgrade_schema``.
    final_sphere_contacts_per_fibre: Mapped[float | None] = mapped_column(Float, nullable=True)
    deposited_sphere_contacts_per_fibre: Mapped[float | None] = mapped_column(Float, nullable=True)


class JobTag(Base):
    """One tag of one job: what ``GET /jobs?tag=`` filters by in SQL. (Filtering the JSON list instead
    meant reading every job of the user to serve one page: 1.8-2.0 s a page at 5,000 jobs on SQLite.)
    Added 2026-12-21; a catalog made before gets it filled from its jobs' tags when it is opened."""
    __tablename__ = "job_tags"
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id"), primary_key=True)
    tag: Mapped[str] = mapped_column(Text, primary_key=True, index=True)


def tag_rows(tags):
    """The JobTag rows of a job's tags (each tag once)."""
    return [JobTag(tag=tag) for tag in dict.fromkeys(tags)]


def _set_wal(dbapi_connection, wait_s=30.0):
    """Put an SQLite catalog in WAL mode. The switch needs the database to itself for a moment, and
    SQLite answers "database is locked" at once, without its busy timeout, when another connection
    holds it then: six processes opening a new catalog together failed so (2026-12-21, once in a CI
    run; again at the second of 40 tries by hand, and in none of 40 with the retry). So the switch is
    tried again until ``wait_s`` has passed."""
    deadline = time.monotonic() + wait_s
    while True:
        cur = dbapi_connection.cursor()
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as err:
            if "locked" not in str(err) or time.monotonic() > deadline:
                raise
        finally:
            cur.close()
        time.sleep(0.05)


class Catalog:
    """Sessions on one database; creates the tables it needs."""

    def __init__(self, url):
        self.url = url
        kwargs = {"pool_pre_ping": True}
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
        self.engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            @event.listens_for(self.engine, "connect")
            def _wal(dbapi_connection, record):
                _set_wal(dbapi_connection)   # readers do not block the worker's writes
        tags_indexed = inspect(self.engine).has_table(JobTag.__tablename__)
        _create_tables(self.engine)
        upgrade_schema(self.engine)
        if not tags_indexed:
            _backfill_tags(self.engine)
        self.session = sessionmaker(self.engine, expire_on_commit=False)

    def add_user(self, name):
        """Create a user; returns the token (shown once, stored hashed)."""
        if not (0 < len(name) <= 200 and name.isprintable() and name == name.strip()):
            raise ValueError(f"a user name is 1-200 printable characters without spaces at either end "
                             f"(got {name!r})")
        token = "fd_" + secrets.token_urlsafe(32)
        with self.session() as s, s.begin():
            if s.scalar(select(User).where(User.name == name)) is not None:
                raise ValueError(f"user {name!r} exists")
            s.add(User(name=name, token_hash=hash_token(token)))
        return token

    def user_for_token(self, token):
        with self.session() as s:
            return s.scalar(select(User).where(User.token_hash == hash_token(token)))

    def local_user(self):
        """The user an unauthenticated loopback server acts as, made by its first request. Requests
        arriving together at a new catalog all make it: the unique name refuses all but one insert
        (a 500 for the others until 2026-12-25), and those read the one that landed."""
        try:
            with self.session() as s, s.begin():
                user = s.scalar(select(User).where(User.name == "local"))
                if user is None:
                    user = User(name="local", token_hash=hash_token(secrets.token_urlsafe(32)))
                    s.add(user)
                return user
        except IntegrityError:
            with self.session() as s:
                user = s.scalar(select(User).where(User.name == "local"))
                if user is None:
                    raise
                return user


def lock_user(session, user_id):
    """Hold ``user_id``'s row until ``session``'s transaction ends, so that what the transaction counts
    of that user's jobs (the quota) stays true until its insert commits. Eight submissions at once
    under a quota of 3 each counted the jobs before any had inserted, and 5 to 7 of 8 (PostgreSQL)
    or 7 to 8 of 8 (SQLite) were taken, over four tries on each (2026-12-25).

    A no-op UPDATE rather than SELECT ... FOR UPDATE because it locks on both backends: PostgreSQL
    locks the row; SQLite (where Python's sqlite3 begins a transaction before the first write)
    takes the database's write lock, waiting out the busy timeout for a writer before it. It must be
    the transaction's first write, and on SQLite it must come before the statements whose answers
    it protects."""
    session.execute(update(User).where(User.id == user_id).values(id=User.id))


def _create_tables(engine, tries=5):
    """``create_all``, where other processes (API, workers starting together) may be making the same
    tables: one whose CREATE TABLE another beat ("table job_tags already exists", seen when six processes
    opened a catalog made before that table) tries again, and every table is there at the end."""
    for attempt in range(tries):
        try:
            Base.metadata.create_all(engine)
            return
        except Exception:
            missing = set(Base.metadata.tables) - set(inspect(engine).get_table_names())
            if not missing:
                return
            if attempt == tries - 1:
                raise


def metric_value(summary, name):
    """The catalog column value of metric ``name`` in a run's summary: a float, or None where the
    summary lacks a number for it (the worker on finishing a job and ``upgrade_schema`` on old ones)."""
    value = summary.get(name) if isinstance(summary, dict) else None
    return float(value) if isinstance(value, (int, float)) else None


def upgrade_schema(engine, metadata=None):
    """Add the columns a catalog made by an earlier version lacks, and fill metric columns from the
    summaries it already holds; returns the names of the columns added.

    ``create_all`` makes missing tables but never alters an existing one, so a column added to a model
    since a database was made would otherwise fail every query of it. Only additive changes are made
    here: a new column must be nullable, else this refuses with the column's name rather than guess a
    value for the rows there; its indexes are made with it. Several processes (API, workers) may open the
    catalog at once: one that finds its ALTER beaten by another's checks that the column is there now.
    """
    added = []
    for table in (metadata or Base.metadata).sorted_tables:
        have = {c["name"] for c in inspect(engine).get_columns(table.name)}
        for column in table.columns:
            if column.name in have:
                continue
            if not column.nullable:
                raise RuntimeError(f"catalog table {table.name!r} lacks column {column.name!r}, which may not "
                                   "be NULL for the rows already there; migrate this database by hand")
            ddl = (f"ALTER TABLE {table.name} ADD COLUMN {column.name} "
                   f"{column.type.compile(dialect=engine.dialect)}")
            try:
                with engine.begin() as conn:
                    conn.execute(text(ddl))
            except Exception:
                if column.name not in {c["name"] for c in inspect(engine).get_columns(table.name)}:
                    raise
                continue                      # another process added it first
            added.append(f"{table.name}.{column.name}")
            for index in table.indexes:
                if column.name in index.columns:
                    index.create(engine, checkfirst=True)
    metrics = [name for name in METRICS if f"{Job.__tablename__}.{name}" in added]
    if metrics:
        _backfill_metrics(engine, metrics)
    # Every open, not only the one that adds the column: the rows an older process inserted since
    # (it knows no run_key) get theirs too. One indexed query where there are none.
    _backfill_run_keys(engine)
    return added


def _backfill_metrics(engine, names, batch=500):
    """Metric columns ``names`` of existing jobs, from each job's stored summary (read ``batch`` jobs
    at a time: a summary holds every stage's numbers, and a catalog may hold many thousand jobs)."""
    with engine.begin() as conn:
        ids = conn.scalars(select(Job.id).where(Job.summary.is_not(None)).order_by(Job.id)).all()
        for at in range(0, len(ids), batch):
            rows = conn.execute(select(Job.id, Job.summary).where(Job.id.in_(ids[at:at + batch]))).all()
            for job_id, summary in rows:
                values = {n: v for n in names if (v := metric_value(summary, n)) is not None}
                if values:
                    conn.execute(update(Job).where(Job.id == job_id).values(**values))


def _backfill_run_keys(engine, batch=100):
    """The ``run_key`` of the jobs without one (inserted before the column, or since by a process of
    an earlier version), from each job's stored spec, ``batch`` at a time (an explicit network's spec
    holds every sphere). Another process filling them at the same time writes the same keys."""
    from engine.progress import run_key

    with engine.begin() as conn:
        ids = conn.scalars(select(Job.id).where(Job.run_key.is_(None)).order_by(Job.id)).all()
        for at in range(0, len(ids), batch):
            rows = conn.execute(select(Job.id, Job.spec).where(Job.id.in_(ids[at:at + batch]))).all()
            for job_id, spec in rows:
                if isinstance(spec, dict):
                    conn.execute(update(Job).where(Job.id == job_id).values(run_key=run_key(spec)))


def _backfill_tags(engine, batch=500, tries=5):
    """The job_tags rows of a catalog made before that table, from its jobs' tag lists. Other processes
    may be filling it at the same time, or adding new jobs' rows (an API that found the table made):
    rows already there are left alone, and a batch whose rows another transaction wrote first is tried
    again, so every job's tags are there once at the end."""
    for attempt in range(tries):
        try:
            with engine.begin() as conn:
                ids = conn.scalars(select(Job.id).order_by(Job.id)).all()
                for at in range(0, len(ids), batch):
                    some = ids[at:at + batch]
                    have = set(conn.execute(select(JobTag.job_id, JobTag.tag).where(JobTag.job_id.in_(some))).all())
                    rows = conn.execute(select(Job.id, Job.tags).where(Job.id.in_(some))).all()
                    values = [{"job_id": job_id, "tag": tag} for job_id, tags in rows
                              for tag in dict.fromkeys(tags or []) if (job_id, tag) not in have]
                    if values:
                        conn.execute(JobTag.__table__.insert(), values)
            return
        except IntegrityError:
            if attempt == tries - 1:
                raise


def indexed_fields(spec):
    """Spec columns of a job from its validated spec."""
    from engine.network import mean_length

    net = spec.network
    out = {"spheres": spec.sphere_count(), "friction": spec.material.friction, "adhesion": False,
           "fibre_count": None, "fibre_length_m": None}
    if net.kind == "generated":
        length = net.fibres.length
        out["fibre_count"] = net.fibres.count
        out["fibre_length_m"] = mean_length(length)      # (of the distribution as [min, max] truncates it)
    elif net.kind == "explicit":
        out["fibre_count"] = len(net.fibres)
        out["fibre_length_m"] = sum(len(f.centres) for f in net.fibres) * spec.material.diameter / len(net.fibres)
    return out
