r"""The session store: an append-only event log in SQLite (stdlib ``sqlite3``).

The log is the source of truth of every session: the model and each proposal
are a pure function of it (:mod:`prefopt.session.engine`), undo and restore
are events, and nothing is ever updated or deleted (triggers refuse it).

Durability and concurrency:

- WAL journal, ``synchronous=FULL``: a write returns only after its commit is
  on disk, so an answer acknowledged to a person survives a crash or a power
  cut of the process;
- every write is one ``BEGIN IMMEDIATE`` transaction that re-reads the log,
  runs the caller's check against it and appends, so two processes (or two
  pages) never both append to the same open trial; other writers wait up to
  the busy timeout;
- an answer carries a client token, unique per session: a retried request
  finds its first record instead of writing a second;
- a lease row per served session lets one process at a time serve it.

Schema versions: 1 (sessions and events), 2 (client tokens, leases). Opening
a version-1 file migrates it in place, in one transaction.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefopt.session.errors import SessionConflictError, SessionNotFoundError, StoreError

__all__ = ["SCHEMA_V1", "SCHEMA_VERSION", "Event", "EventStore"]

SCHEMA_VERSION = 2

#: The first schema, kept to create version-1 files in migration tests.
SCHEMA_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    subject TEXT NOT NULL,
    config TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session INTEGER NOT NULL REFERENCES sessions(id),
    trial INTEGER,
    type TEXT NOT NULL,
    payload TEXT NOT NULL,
    time REAL NOT NULL
);
CREATE INDEX events_by_session ON events(session, id);
CREATE TRIGGER events_no_update BEFORE UPDATE ON events
    BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
CREATE TRIGGER events_no_delete BEFORE DELETE ON events
    BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
INSERT INTO meta VALUES ('schema_version', '1');
"""

_MIGRATIONS: dict[int, str] = {
    # 1 -> 2: client tokens (idempotent answers) and serve leases
    1: """
    ALTER TABLE events ADD COLUMN token TEXT;
    CREATE UNIQUE INDEX events_by_token ON events(session, token) WHERE token IS NOT NULL;
    CREATE TABLE leases (
        session INTEGER PRIMARY KEY,
        owner TEXT NOT NULL,
        host TEXT NOT NULL,
        pid INTEGER NOT NULL,
        expires REAL NOT NULL
    );
    UPDATE meta SET value = '2' WHERE key = 'schema_version';
    """,
}


@dataclass(frozen=True)
class Event:
    """One row of the log.

    Attributes:
        id: Position in the log (increasing across the store).
        session: Session id.
        trial: Trial number the event belongs to (None for session-level events).
        type: ``created``, ``proposal``, ``answer``, ``skip``, ``invalid``,
            ``undo``, ``restore`` or ``note``.
        payload: The event's content (JSON).
        time: Unix time of the commit.
        token: Client token (answers), else None.
    """

    id: int
    session: int
    trial: int | None
    type: str
    payload: dict[str, Any]
    time: float
    token: str | None = None


def _row_event(row: Sequence[Any]) -> Event:
    return Event(row[0], row[1], row[2], row[3], json.loads(row[4]), row[5], row[6])


class EventStore:
    """An open store file (one SQLite connection, safe to share between threads)."""

    def __init__(self, path: str | Path, *, timeout: float = 30.0) -> None:
        """Open ``path`` (created when missing) and migrate it to :data:`SCHEMA_VERSION`.

        Args:
            path: The SQLite file.
            timeout: Seconds a write waits for another process's transaction.

        Raises:
            StoreError: If the file is not a store or has a newer schema.
        """
        self.path = Path(path)
        if self.path.is_dir():
            raise StoreError(f"store path {str(self.path)!r} is a folder, expected a file")
        if not self.path.parent.is_dir():
            raise StoreError(f"the folder of the store {str(self.path)!r} does not exist")
        self._lock = threading.RLock()
        try:
            self.conn = sqlite3.connect(
                str(self.path), timeout=timeout, isolation_level=None, check_same_thread=False
            )
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=FULL")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self._migrate()
        except sqlite3.DatabaseError as err:
            raise StoreError(f"{str(self.path)!r} is not a prefopt session store: {err}") from err

    # schema -------------------------------------------------------------------------
    def schema_version(self) -> int:
        """The schema version of the file (0 for an empty file)."""
        tables = {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master")}
        if "meta" not in tables:
            if tables:
                raise StoreError(
                    f"{str(self.path)!r} is an SQLite file but not a session store "
                    f"(tables {sorted(tables)})"
                )
            return 0
        row = self.conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        return int(row[0]) if row else 0

    def _migrate(self) -> None:
        with self._lock:
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                version = self.schema_version()
                if version > SCHEMA_VERSION:
                    raise StoreError(
                        f"store schema version {version} is newer than this prefopt's "
                        f"{SCHEMA_VERSION}: upgrade prefopt"
                    )
                if version == 0:
                    self._script(SCHEMA_V1)
                    version = 1
                while version < SCHEMA_VERSION:
                    self._script(_MIGRATIONS[version])
                    version += 1
                self.conn.execute("COMMIT")
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise

    def _script(self, script: str) -> None:
        # executescript would commit the open transaction: run statement by statement
        statement = ""
        for line in script.splitlines(keepends=True):
            statement += line
            if sqlite3.complete_statement(statement):
                self.conn.execute(statement)
                statement = ""

    # reads --------------------------------------------------------------------------
    def sessions(self) -> list[dict[str, Any]]:
        """Every session: ``id, subject, config (dict), created``."""
        with self._lock:
            rows = self.conn.execute(
                "SELECT id, subject, config, created FROM sessions ORDER BY id"
            ).fetchall()
        return [
            {"id": r[0], "subject": r[1], "config": json.loads(r[2]), "created": r[3]} for r in rows
        ]

    def session(self, session_id: int) -> dict[str, Any]:
        """One session's row.

        Args:
            session_id: The session id.

        Returns:
            ``{"id", "subject", "config" (dict), "created"}``.

        Raises:
            SessionNotFoundError: If there is no such session (also for an id
                that is not an integer or beyond 64 bits).
        """
        if isinstance(session_id, bool) or not isinstance(session_id, int):
            raise SessionNotFoundError(f"session ids are integers, got {session_id!r}")
        if not -(2**63) <= session_id <= 2**63 - 1:  # (SQLite's integers are 64-bit)
            raise SessionNotFoundError(
                f"no session {session_id}: session ids are 64-bit integers (at most 2^63 - 1)"
            )
        with self._lock:
            row = self.conn.execute(
                "SELECT id, subject, config, created FROM sessions WHERE id = ?", (session_id,)
            ).fetchone()
        if row is None:
            raise SessionNotFoundError(
                f"no session {session_id} in {str(self.path)!r} "
                f"({len(self.sessions())} sessions there)"
            )
        return {"id": row[0], "subject": row[1], "config": json.loads(row[2]), "created": row[3]}

    def events(self, session_id: int, after: int = 0) -> list[Event]:
        """The events of a session with ``id > after``, in log order.

        Args:
            session_id: The session id.
            after: Only events after this id (0: all).

        Returns:
            The :class:`Event` list.
        """
        with self._lock:
            rows = self.conn.execute(
                "SELECT id, session, trial, type, payload, time, token FROM events "
                "WHERE session = ? AND id > ? ORDER BY id",
                (session_id, after),
            ).fetchall()
        return [_row_event(r) for r in rows]

    # writes -------------------------------------------------------------------------
    def create_session(self, subject: str, config: dict[str, Any]) -> tuple[int, Event]:
        """Add a session and its ``created`` event (one durable transaction).

        Args:
            subject: The subject's name.
            config: The session config as JSON-ready data.

        Returns:
            ``(session id, the created event)``.
        """
        now = time.time()
        text = json.dumps(config, sort_keys=True)
        with self._lock:
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                cur = self.conn.execute(
                    "INSERT INTO sessions (subject, config, created) VALUES (?, ?, ?)",
                    (subject, text, now),
                )
                sid = int(cur.lastrowid or 0)
                event = self._insert(sid, None, "created", {"subject": subject}, None, now)
                self.conn.execute("COMMIT")
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise
        return sid, event

    def append(
        self,
        session_id: int,
        type: str,
        trial: int | None,
        payload: dict[str, Any],
        *,
        token: str | None = None,
        check: Callable[[list[Event]], bool] | None = None,
        after: int = 0,
        durable: bool = True,
    ) -> tuple[Event | None, bool]:
        """Append one event atomically after ``check`` accepts the current log.

        Inside one ``BEGIN IMMEDIATE`` transaction: an event with the same
        ``token`` is returned as is (nothing written); ``check`` gets the
        session's events with ``id > after`` (those the caller has not seen)
        and raises to refuse, or returns True when nothing needs writing; then
        the event is inserted and committed durably.

        Args:
            durable: Commit with ``synchronous=FULL`` (on disk when this
                returns); False uses ``NORMAL`` (WAL: durable at the next
                checkpoint or full commit), for events that can be recomputed
                from the log, such as proposals.

        Returns:
            ``(event, written)``: the earlier event of the same token and False,
            ``(None, False)`` when ``check`` returned True, else the new event
            and True.

        Raises:
            SessionConflictError: If ``token`` was used for a different event.
            Whatever ``check`` raises.
        """
        with self._lock:
            self.conn.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                if token is not None:
                    row = self.conn.execute(
                        "SELECT id, session, trial, type, payload, time, token FROM events "
                        "WHERE session = ? AND token = ?",
                        (session_id, token),
                    ).fetchone()
                    if row is not None:
                        self.conn.execute("ROLLBACK")
                        prior = _row_event(row)
                        if prior.trial != trial or prior.payload != payload:
                            raise SessionConflictError(
                                f"token {token!r} was already used for event {prior.id} "
                                f"(trial {prior.trial}, {prior.payload}); send a new token "
                                "for a new answer"
                            )
                        return prior, False
                if check is not None and check(self.events(session_id, after)):
                    self.conn.execute("ROLLBACK")
                    return None, False
                event = self._insert(session_id, trial, type, payload, token, time.time())
                self.conn.execute("COMMIT")
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise
        return event, True

    def _insert(
        self,
        session_id: int,
        trial: int | None,
        type: str,
        payload: dict[str, Any],
        token: str | None,
        now: float,
    ) -> Event:
        text = json.dumps(payload, sort_keys=True)
        cur = self.conn.execute(
            "INSERT INTO events (session, trial, type, payload, time, token) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (session_id, trial, type, text, now, token),
        )
        return Event(int(cur.lastrowid or 0), session_id, trial, type, json.loads(text), now, token)

    # leases -------------------------------------------------------------------------
    def acquire_lease(self, key: int, owner: str, ttl: float) -> None:
        """Hold the serve lease ``key`` (a session id, 0 for the whole store) for ``ttl`` s.

        A lease whose holder expired, or whose holder process on this host is
        gone, is taken over; one held by ``owner`` is renewed. The store's
        lease and a session's exclude each other too (a server of the whole
        store serves every session), so a session has one server at a time.

        Args:
            key: Session id, or 0 for the store.
            owner: A token naming the holder (unique per holder).
            ttl: Seconds until the lease expires unless renewed.

        Raises:
            SessionConflictError: If another live holder has it.
        """
        host, pid, now = socket.gethostname(), os.getpid(), time.time()
        with self._lock:
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                rows = self.conn.execute(
                    "SELECT session, owner, host, pid, expires FROM leases "
                    "WHERE ? = 0 OR session IN (?, 0) ORDER BY session = ? DESC, session",
                    (key, key, key),
                ).fetchall()
                for held, holder, where, pid_, expires in rows:
                    if holder == owner or expires <= now:
                        continue
                    if where == host and not _pid_alive(int(pid_)):
                        continue
                    what = "the store" if held == 0 else f"session {held}"
                    wanted = "the store" if key == 0 else f"session {key}"
                    also = "" if held == key else f", which {wanted} would share"
                    raise SessionConflictError(
                        f"{what} is already served by process {pid_} on {where} (lease "
                        f"until {time.strftime('%H:%M:%S', time.localtime(expires))}){also}; "
                        "stop that server first"
                    )
                self.conn.execute(
                    "INSERT OR REPLACE INTO leases (session, owner, host, pid, expires) "
                    "VALUES (?, ?, ?, ?, ?)",
                    (key, owner, host, pid, now + ttl),
                )
                self.conn.execute("COMMIT")
            except BaseException:
                if self.conn.in_transaction:
                    self.conn.execute("ROLLBACK")
                raise

    def release_lease(self, key: int, owner: str) -> None:
        """Give the lease ``key`` back if ``owner`` holds it.

        Args:
            key: Session id, or 0 for the store.
            owner: The holder's token.
        """
        with self._lock:
            self.conn.execute("DELETE FROM leases WHERE session = ? AND owner = ?", (key, owner))

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self.conn.close()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
