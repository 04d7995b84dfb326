"""The SQLite event log: round trip, append-only, tokens, migration from v1, leases."""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path

import pytest

from prefopt.session.errors import SessionConflictError, SessionNotFoundError, StoreError
from prefopt.session.store import SCHEMA_V1, SCHEMA_VERSION, EventStore


def _store(tmp_path: Path) -> EventStore:
    return EventStore(tmp_path / "s.db")


def test_round_trip_of_sessions_and_events(tmp_path: Path):
    store = _store(tmp_path)
    sid, created = store.create_session("S01", {"name": "cfg", "seed": 1})
    store.append(sid, "proposal", 1, {"items": [[0.5, 0.25]], "seed": 7})
    ev, written = store.append(sid, "answer", 1, {"kind": "tie"}, token="t1")
    assert written and ev is not None
    store.close()
    again = EventStore(tmp_path / "s.db")
    assert again.sessions() == [
        {
            "id": sid,
            "subject": "S01",
            "config": {"name": "cfg", "seed": 1},
            "created": again.sessions()[0]["created"],
        }
    ]
    events = again.events(sid)
    assert [e.type for e in events] == ["created", "proposal", "answer"]
    assert events[1].payload == {"items": [[0.5, 0.25]], "seed": 7}
    assert events[2].token == "t1" and events[2].trial == 1 and events[0].id == created.id
    assert again.events(sid, after=events[1].id) == events[2:]


def test_wal_and_full_sync_are_on(tmp_path: Path):
    store = _store(tmp_path)
    assert store.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_events_cannot_be_updated_or_deleted(tmp_path: Path):
    store = _store(tmp_path)
    sid, _ = store.create_session("S01", {})
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        store.conn.execute("UPDATE events SET type = 'x'")
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        store.conn.execute("DELETE FROM events")
    assert len(store.events(sid)) == 1


def test_repeated_token_returns_the_first_event_and_writes_nothing(tmp_path: Path):
    store = _store(tmp_path)
    sid, _ = store.create_session("S01", {})
    first, w1 = store.append(sid, "answer", 1, {"kind": "tie"}, token="tok")
    second, w2 = store.append(sid, "answer", 1, {"kind": "tie"}, token="tok")
    assert (w1, w2) == (True, False) and second == first
    with pytest.raises(SessionConflictError, match="already used"):
        store.append(sid, "answer", 1, {"kind": "skip"}, token="tok")
    assert len(store.events(sid)) == 2


def test_check_refusal_rolls_back_and_true_skips_the_write(tmp_path: Path):
    store = _store(tmp_path)
    sid, _ = store.create_session("S01", {})

    def refuse(new):
        raise SessionConflictError("no")

    with pytest.raises(SessionConflictError):
        store.append(sid, "answer", 1, {}, check=refuse)
    event, written = store.append(sid, "answer", 1, {}, check=lambda new: True)
    assert (event, written) == (None, False)
    assert [e.type for e in store.events(sid)] == ["created"]
    assert not store.conn.in_transaction


def test_two_connections_see_each_others_commits(tmp_path: Path):
    a, b = _store(tmp_path), _store(tmp_path)
    sid, _ = a.create_session("S01", {})
    b.append(sid, "note", None, {"text": "hello"})
    assert [e.type for e in a.events(sid)] == ["created", "note"]


def test_unknown_session_raises_not_found(tmp_path: Path):
    store = _store(tmp_path)
    with pytest.raises(SessionNotFoundError, match="no session 9"):
        store.session(9)


@pytest.mark.parametrize("session_id", [2**63, 2**70, -(2**63) - 1])
def test_a_session_id_beyond_64_bits_raises_not_found(tmp_path: Path, session_id: int):
    store = _store(tmp_path)
    with pytest.raises(SessionNotFoundError, match="64-bit"):
        store.session(session_id)


def test_version_1_store_migrates_and_keeps_its_events(tmp_path: Path):
    path = tmp_path / "v1.db"
    conn = sqlite3.connect(path)
    conn.executescript(SCHEMA_V1)
    conn.execute("INSERT INTO sessions (subject, config, created) VALUES ('S01', '{}', 1.0)")
    conn.execute(
        "INSERT INTO events (session, trial, type, payload, time) "
        "VALUES (1, NULL, 'created', ?, 1.0)",
        (json.dumps({"subject": "S01"}),),
    )
    conn.commit()
    conn.close()
    store = EventStore(path)
    assert store.schema_version() == SCHEMA_VERSION == 2
    assert [e.type for e in store.events(1)] == ["created"]
    assert store.events(1)[0].token is None
    _, written = store.append(1, "answer", 1, {"kind": "tie"}, token="t")
    assert written and store.append(1, "answer", 1, {"kind": "tie"}, token="t")[1] is False


def test_newer_schema_and_foreign_files_are_refused(tmp_path: Path):
    path = tmp_path / "new.db"
    _store(tmp_path).close()
    conn = sqlite3.connect(tmp_path / "s.db")
    conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="newer"):
        EventStore(tmp_path / "s.db")
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE other (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="not a session store"):
        EventStore(path)
    (tmp_path / "junk.db").write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(StoreError):
        EventStore(tmp_path / "junk.db")


def test_a_live_lease_refuses_a_second_holder_and_is_given_back(tmp_path: Path):
    a, b = _store(tmp_path), _store(tmp_path)
    sid, _ = a.create_session("S01", {})
    a.acquire_lease(sid, "owner-a", ttl=30)
    a.acquire_lease(sid, "owner-a", ttl=30)  # renewal
    with pytest.raises(SessionConflictError, match="already served"):
        b.acquire_lease(sid, "owner-b", ttl=30)
    a.release_lease(sid, "owner-a")
    b.acquire_lease(sid, "owner-b", ttl=30)


def test_an_expired_lease_is_taken_over(tmp_path: Path):
    a, b = _store(tmp_path), _store(tmp_path)
    sid, _ = a.create_session("S01", {})
    a.acquire_lease(sid, "owner-a", ttl=-1)
    b.acquire_lease(sid, "owner-b", ttl=30)
    row = b.conn.execute("SELECT owner FROM leases WHERE session = ?", (sid,)).fetchone()
    assert row[0] == "owner-b"


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_two_processes_racing_for_one_trial_record_one_answer(tmp_path: Path):
    path = tmp_path / "race.db"
    store = EventStore(path)
    sid, _ = store.create_session("S01", {})
    store.close()
    go_r, go_w = os.pipe()
    pids = []
    for who in range(4):
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the children
            code = 3
            try:
                os.close(go_w)
                mine = EventStore(path)
                os.read(go_r, 1)  # wait for the start

                def only_one(new: list) -> bool:
                    if any(e.type == "answer" and e.trial == 1 for e in new):
                        raise SessionConflictError("trial 1 is closed")
                    return False

                try:
                    mine.append(sid, "answer", 1, {"who": who}, token=f"c{who}", check=only_one)
                    code = 0
                except SessionConflictError:
                    code = 1
            finally:
                os._exit(code)
        pids.append(pid)
    os.close(go_r)
    os.write(go_w, b"x" * 4)
    codes = sorted(os.WEXITSTATUS(os.waitpid(p, 0)[1]) for p in pids)
    os.close(go_w)
    assert codes == [0, 1, 1, 1]
    answers = [e for e in EventStore(path).events(sid) if e.type == "answer"]
    assert len(answers) == 1


def test_the_store_lease_and_a_session_lease_exclude_each_other(tmp_path: Path):
    a, b = _store(tmp_path), _store(tmp_path)
    sid, _ = a.create_session("S01", {})
    other, _ = a.create_session("S02", {})
    a.acquire_lease(sid, "owner-a", ttl=30)
    with pytest.raises(SessionConflictError, match=f"session {sid} is already served"):
        b.acquire_lease(0, "owner-b", ttl=30)  # the whole store would serve it too
    b.acquire_lease(other, "owner-b", ttl=30)  # another session has its own server
    a.release_lease(sid, "owner-a")
    b.release_lease(other, "owner-b")
    b.acquire_lease(0, "owner-b", ttl=30)
    with pytest.raises(SessionConflictError, match="the store is already served"):
        a.acquire_lease(sid, "owner-a", ttl=30)
    b.release_lease(0, "owner-b")
    a.acquire_lease(sid, "owner-a", ttl=30)
    a.close()
    b.close()
