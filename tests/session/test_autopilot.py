"""The autopilot: the path of a person, pure answers, and crash durability under SIGKILL."""

from __future__ import annotations

import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import prefopt
from prefopt.exceptions import InputDataError
from prefopt.session.autopilot import make_subject, run_autopilot
from prefopt.session.config import load_config
from prefopt.session.log import RESPONSE_TYPES, fold
from prefopt.session.service import SessionService
from prefopt.session.store import EventStore

SUBJECT = "cospar-2d:3"


def test_two_runs_of_a_subject_give_the_same_session(tmp_path: Path):
    histories = []
    for name in ("a.db", "b.db"):
        svc = SessionService(tmp_path / name)
        sid = svc.new_session("cospar-2d", "S01")["session"]
        status = run_autopilot(svc, sid, SUBJECT, 8)
        assert status["trials_answered"] == 8
        histories.append([(h["trial"], h["answer"], h["actions"]) for h in svc.history(sid)])
        svc.close()
    assert histories[0] == histories[1]
    kinds = {a["kind"] for _, a, _ in histories[0]}
    assert "preference" in kinds and "continue" in kinds


def test_bad_subjects_are_refused():
    cfg = load_config("cospar-2d")
    for spec in ("exo:x", "cospar-2d:100", "robot:1", "exo:1"):
        with pytest.raises(InputDataError):
            make_subject(spec, cfg)


@pytest.mark.robots
def test_exo_subject_answers_an_exo_gait_session(tmp_path: Path):
    svc = SessionService(tmp_path / "s.db")
    sid = svc.new_session("exo-gait", "S01")["session"]
    status = run_autopilot(svc, sid, "exo:2", 4)
    assert status["trials_answered"] == 4
    assert all(h["kind"] != "invalid" for h in svc.history(sid))
    svc.close()


def _child(path: Path, sid: int, fd: int) -> None:
    """Answer forever, writing one line per acknowledged answer (a pipe write is atomic)."""
    code = 1
    try:
        torch.set_num_threads(1)
        svc = SessionService(path)

        def ack(a: dict) -> None:
            line = json.dumps({"event": a["event"], "token": a["token"], "trial": a["trial"]})
            os.write(fd, (line + "\n").encode())

        run_autopilot(svc, sid, SUBJECT, 10**6, on_ack=ack, max_steps=10**6)
        code = 0
    finally:
        os._exit(code)


def _check_store(path: Path, acked: dict[str, int]) -> dict[int, int]:
    """Every acknowledged answer once, no half-recorded trial; returns answered per session."""
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()
    store = EventStore(path)
    answered = {}
    try:
        for row in store.sessions():
            events = store.events(row["id"])
            state = fold(events)  # asserts a response only ever answers an open proposal
            proposed: set[int] = set()
            for e in events:
                if e.type == "proposal":
                    proposed.add(e.trial)  # type: ignore[arg-type]
                elif e.type in RESPONSE_TYPES:
                    assert e.trial in proposed, f"response to trial {e.trial} without proposal"
            trials = [r.trial for r in state.responses]
            assert trials == list(range(1, len(trials) + 1)), "a trial answered twice or skipped"
            answered[row["id"]] = len(trials)
        by_token = {
            tok: eid
            for eid, tok in store.conn.execute(
                "SELECT id, token FROM events WHERE token IS NOT NULL"
            )
        }
        for token, event in acked.items():
            assert by_token.get(token) == event, f"acknowledged {token} is not in the store"
        (dupes,) = store.conn.execute(
            "SELECT COUNT(*) - COUNT(DISTINCT session || '/' || token) FROM events "
            "WHERE token IS NOT NULL"
        ).fetchone()
        assert dupes == 0
    finally:
        store.close()
    return answered


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_sigkilled_autopilot_loses_no_acknowledged_answer(tmp_path: Path):
    path = tmp_path / "crash.db"
    setup = SessionService(path)
    sids = [setup.new_session("cospar-2d", f"S{i:02d}")["session"] for i in range(4)]
    setup.close()
    rng = random.Random(1234)
    acked: dict[str, int] = {}
    progress: dict[int, list[int]] = {sid: [] for sid in sids}
    kills = 52
    for k in range(kills):
        sid = sids[k % len(sids)]
        read_fd, write_fd = os.pipe()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child
            os.close(read_fd)
            _child(path, sid, write_fd)
        os.close(write_fd)
        time.sleep(rng.uniform(0.05, 0.5))
        os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
        data = b""
        while chunk := os.read(read_fd, 65536):
            data += chunk
        os.close(read_fd)
        for line in data.decode().splitlines():
            ack = json.loads(line)
            assert ack["token"] not in acked
            acked[ack["token"]] = ack["event"]
        answered = _check_store(path, acked)
        progress[sid].append(answered[sid])
    for counts in progress.values():
        assert counts == sorted(counts), "a session lost answers between kills"
    assert len(acked) >= kills // 4  # the kills hit while answering, not only while starting
    # each session resumes where it was
    svc = SessionService(path)
    for sid in sids:
        before = svc.status(sid)["trials_answered"]
        status = run_autopilot(svc, sid, SUBJECT, before + 2)
        assert status["trials_answered"] == before + 2
    svc.close()
    _check_store(path, acked)


def test_killed_cli_autopilot_resumes_on_rerun(tmp_path: Path):
    path = tmp_path / "cli.db"
    svc = SessionService(path)
    sid = svc.new_session("cospar-2d", "S01")["session"]
    svc.close()
    root = Path(prefopt.__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    env["OMP_NUM_THREADS"] = "1"
    cmd = [
        sys.executable,
        "-c",
        "from prefopt.cli import main; main()",
        "session",
        "autopilot",
        "--store",
        str(path),
        "--session",
        str(sid),
        "--subject",
        SUBJECT,
        "--json",
    ]
    proc = subprocess.Popen([*cmd, "--trials", "400"], stdout=subprocess.PIPE, env=env)
    assert proc.stdout is not None
    acked = {}
    deadline = time.monotonic() + 120
    while len(acked) < 3 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        ack = json.loads(line)
        acked[ack["token"]] = ack["ack"]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    assert len(acked) >= 3
    _check_store(path, acked)
    svc = SessionService(path)
    before = svc.status(sid)["trials_answered"]
    svc.close()
    done = subprocess.run(
        [*cmd, "--trials", str(before + 2)], capture_output=True, env=env, timeout=120, check=True
    )
    final = json.loads(done.stdout.decode().splitlines()[-1])["done"]
    assert final["trials_answered"] == before + 2
    _check_store(path, acked)
