"""Engine setup: URLs, SQLite pragmas (WAL, busy timeout, foreign keys), schema creation and version.

`connect(url)` opens the database for the driver (creating our `snn_` tables when missing);
`connect_readonly(url)` opens it so that no statement can change it (SQLite: URI mode=ro plus
PRAGMA query_only; other backends: read-only transactions).
"""
from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, inspect, select
from sqlalchemy.engine import make_url
from sqlalchemy.exc import (
    ArgumentError,
    DatabaseError,
    IntegrityError,
    NoSuchModuleError,
    OperationalError,
    ProgrammingError,
)
from sqlalchemy.orm import Session

from snnsweep.errors import UserError, echo, error_reason
from snnsweep.results.schema import OPTUNA_TABLES, SCHEMA_VERSION, SNN_TABLES, Meta, loads_stored_json

DEFAULT_DB = "storage/snnsweep.db"
SCHEMA_TRIES = 10  # creating the schema races with other drivers on a fresh database (one loss per table at most)
BUSY_TIMEOUT_MS = 30_000  # a reader (query, dashboards, optuna-dashboard) never sees "database is locked" quickly


def resolve_url(db: str | None) -> str:
    """A SQLAlchemy URL, or a plain file path meaning SQLite; None: $SNNSWEEP_DB or storage/snnsweep.db."""
    db = db or os.environ.get("SNNSWEEP_DB") or DEFAULT_DB
    if "://" not in db:
        return f"sqlite:///{Path(db).expanduser().resolve()}"
    try:
        url = make_url(db)
    except ArgumentError as exc:
        raise UserError(f"invalid database URL {echo(db)}: {exc}") from None
    shown = echo(url.render_as_string(hide_password=True))
    try:  # the dialect and its driver module, loaded here so that a missing one is one line, not a traceback
        url.get_dialect().import_dbapi()
    except NoSuchModuleError:
        hint = "; for PostgreSQL use postgresql+psycopg://" if url.get_backend_name() == "postgres" else ""
        raise UserError(f"database URL {shown}: SQLAlchemy has no dialect {echo(url.drivername)}{hint}") from None
    except ImportError as exc:
        raise UserError(f"database URL {shown}: its driver module {echo(exc.name or str(exc))} is not installed "
                        "(PostgreSQL: pip install 'snnsweep[postgres]' and use postgresql+psycopg://)") from None
    return db


def sqlite_path(url: str) -> Path | None:
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database.removeprefix("file:") if u.query.get("uri") == "true" else u.database)


def _in_memory(url: str) -> bool:
    """A SQLite database that lives in this process only (sqlite://, :memory:, file::memory:, mode=memory)."""
    u = make_url(url)
    return u.get_backend_name() == "sqlite" and (
        not u.database or u.database in (":memory:", "file::memory:") or u.query.get("mode") == "memory")


def _asks_read_only(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite" and make_url(url).query.get("mode") == "ro"


def _check_persistent(url: str) -> None:
    if _in_memory(url):
        raise UserError(f"--db {echo(url)} is an in-memory database: it holds nothing, and what a command stored "
                        "there would be lost at exit; pass a file path or a server's URL")


# pragmas that take an argument and only read (SQLAlchemy's inspector uses them)
READ_PRAGMAS = {"table_info", "table_xinfo", "index_list", "index_info", "index_xinfo", "foreign_key_list", "table_list"}


def _read_only_authorizer(action: int, arg1: object, arg2: object, _db: object, _trigger: object) -> int:
    """Beyond mode=ro and query_only: no ATTACH (another file could be written) and no pragma changes."""
    if action in (sqlite3.SQLITE_ATTACH, sqlite3.SQLITE_DETACH):
        return sqlite3.SQLITE_DENY
    if action == sqlite3.SQLITE_PRAGMA and arg2 is not None and arg1 not in READ_PRAGMAS:
        return sqlite3.SQLITE_DENY
    return sqlite3.SQLITE_OK


def _sqlite_pragmas(engine: Engine, readonly: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:  # noqa: ANN001
        cur = dbapi_conn.cursor()
        cur.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA foreign_keys = ON")
        if readonly:
            cur.execute("PRAGMA query_only = ON")
            dbapi_conn.set_authorizer(_read_only_authorizer)
        else:  # WAL itself is switched on by connect(), once the schema version has been checked
            cur.execute("PRAGMA synchronous = NORMAL")  # WAL + NORMAL: durable at checkpoints, never corrupt
        cur.close()


def _wrap_db_error(url: str, exc: Exception) -> UserError:
    msg = error_reason(exc)
    if "not a database" in msg or "malformed" in msg:
        return UserError(f"{make_url(url).render_as_string(hide_password=True)} is not a valid SQLite database ({msg})")
    return UserError(f"cannot open database {make_url(url).render_as_string(hide_password=True)}: {msg}")


def _check_file(path: Path, create: bool) -> None:
    """A SQLite file that exists (or, with `create`, a folder it can be created in); else one line."""
    try:
        if create:
            path.parent.mkdir(parents=True, exist_ok=True)
        elif not path.exists():
            raise UserError(f"no results database at {echo(str(path))} (run a sweep first, or pass --db)")
        if path.exists() and not path.is_file():  # /dev/null, a folder, a FIFO: SQLite would misread or block
            raise UserError(f"{echo(str(path))} is not a regular file, so it cannot be a results database")
    except OSError as exc:  # a name too long, a parent that is a file, no permission, ...
        raise UserError(f"cannot open database {echo(str(path))}: {exc.strerror or exc}") from None


def connect(db: str | None = None, create: bool = True, writes: bool | None = None) -> Engine:
    """Engine for reading and writing results; creates the `snn_` tables (only those) if missing.

    A SQLite URL with ?mode=ro is honoured: read-only for a command that only reads, refused for one
    that stores results (`writes`; by default the commands that create, i.e. create=True)."""
    url = resolve_url(db)
    _check_persistent(url)
    if _asks_read_only(url):
        if create if writes is None else writes:
            raise UserError(f"--db {echo(url)} asks for a read-only database (mode=ro), and this command stores "
                            "results; drop ?mode=ro")
        return connect_readonly(db)
    path = sqlite_path(url)
    if path is not None:
        _check_file(path, create)
    engine = create_engine(url, future=True, json_deserializer=loads_stored_json)
    sqlite = engine.dialect.name == "sqlite"
    if sqlite:
        _sqlite_pragmas(engine, readonly=False)

    def check() -> None:
        for attempt in range(SCHEMA_TRIES):
            try:
                check_schema(engine, create=create)
                break
            except (OperationalError, IntegrityError, ProgrammingError):
                # drivers started together on a fresh database: another one created a table (or the version
                # row) between our look and our CREATE; look again, and give up only if it keeps failing
                if attempt == SCHEMA_TRIES - 1:
                    raise
        if sqlite and create:
            # WAL (readers never wait for the writer) is a property of the file: set it only after the
            # version check, so that a database from a newer snnsweep, or a reader, changes nothing
            _switch_to_wal(engine)

    return _checked(engine, url, check)


def _switch_to_wal(engine: Engine) -> None:
    """PRAGMA journal_mode = WAL, retried while another connection holds the file.

    The switch needs the file to itself, and SQLite answers "database is locked" at once rather than
    waiting out the busy timeout, so drivers opening a fresh database together retry it here.
    """
    deadline = time.monotonic() + BUSY_TIMEOUT_MS / 1000
    while True:
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA journal_mode = WAL")
            return
        except OperationalError as exc:
            if "locked" not in str(exc.orig) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def connect_readonly(db: str | None = None) -> Engine:
    """Engine on which no statement can write (user SQL runs here)."""
    url = resolve_url(db)
    _check_persistent(url)
    path = sqlite_path(url)
    if path is not None:
        _check_file(path, create=False)
        engine = create_engine(f"sqlite:///file:{path}?mode=ro&uri=true", future=True,
                               json_deserializer=loads_stored_json)
        _sqlite_pragmas(engine, readonly=True)
    else:
        engine = create_engine(url, future=True, execution_options={"postgresql_readonly": True},
                               json_deserializer=loads_stored_json)

    def check() -> None:
        with engine.connect() as conn:
            check_ours(conn, create=False)
            check_version(conn)

    return _checked(engine, url, check)


def _checked(engine: Engine, url: str, check: Callable[[], None]) -> Engine:
    """Run `check` on a new engine; on failure dispose of it and raise one clear UserError."""
    try:
        check()
    except (DatabaseError, OperationalError) as exc:
        engine.dispose()
        raise _wrap_db_error(url, exc) from None
    except UserError:
        engine.dispose()
        raise
    return engine


def check_ours(conn, create: bool) -> None:  # noqa: ANN001
    """Refuse another program's database (a table neither ours nor Optuna's, and none of ours), and one
    without our tables (a new or 0-byte file, an Optuna study's) unless the command creates them."""
    tables = sorted(inspect(conn).get_table_names())
    if Meta.__tablename__ in tables:
        return
    others = [t for t in tables if t not in OPTUNA_TABLES]
    url = conn.engine.url
    where = url.database.removeprefix("file:") if url.get_backend_name() == "sqlite" else \
        url.render_as_string(hide_password=True)
    if others:
        shown = ", ".join(others[:5]) + (f" and {len(others) - 5} more" if len(others) > 5 else "")
        raise UserError(f"{where} is not a snnsweep results database (it holds other tables: {echo(shown)}); "
                        "pass another --db")
    if not create:
        raise UserError(f"{where} holds no snnsweep results ({'only an Optuna study' if tables else 'an empty database'}: "
                        "run a sweep first, or pass --db)")


def check_version(conn) -> None:  # noqa: ANN001
    """Refuse a database written by a newer snnsweep (its schema may mean something we do not know)."""
    if not inspect(conn).has_table(Meta.__tablename__):
        return
    row = conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar()
    if row is not None and int(row) > SCHEMA_VERSION:
        raise UserError(
            f"the results database has schema version {row}, newer than this snnsweep's {SCHEMA_VERSION}; upgrade snnsweep"
        )


def lock_for_writing(conn) -> None:  # noqa: ANN001
    """On SQLite, take the write lock at the transaction's start (BEGIN IMMEDIATE).

    A deferred transaction that reads and then writes upgrades its lock; when another connection
    writes at the same moment SQLite answers "database is locked" at once, without waiting out the
    busy timeout (waiting could deadlock). Transactions that read before they write start with this.
    """
    if conn.dialect.name == "sqlite":
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def check_schema(engine: Engine, create: bool = True) -> None:
    if create:
        # a database that has every table is only read: no write lock, which a running driver may be
        # holding while it writes results (a second driver or reader would wait for it at connect)
        with engine.connect() as conn:
            check_ours(conn, create)
            check_version(conn)
            found = inspect(conn)
            if all(found.has_table(t.name) for t in SNN_TABLES) and \
                    conn.execute(select(Meta.value).where(Meta.key == "schema_version")).scalar() is not None:
                return
    with engine.begin() as conn:
        if create:
            lock_for_writing(conn)
        check_ours(conn, create)
        check_version(conn)
        if create:
            for table in SNN_TABLES:
                table.create(conn, checkfirst=True)
            with Session(bind=conn) as session:
                if session.get(Meta, "schema_version") is None:
                    session.add(Meta(key="schema_version", value=str(SCHEMA_VERSION)))
                    session.flush()
