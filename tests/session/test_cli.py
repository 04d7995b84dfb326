"""The ``prefopt session`` commands, in process (typer's runner): scripts, bad input, export."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from prefopt.cli import app
from prefopt.session.service import SessionService

runner = CliRunner()


def _run(*args: str, input: str | None = None):
    return runner.invoke(app, ["session", *args], input=input)


def _events(store: Path) -> list[tuple]:
    svc = SessionService(store)
    rows = svc.store.conn.execute("SELECT * FROM events ORDER BY id").fetchall()
    svc.close()
    return rows


@pytest.fixture
def store(tmp_path: Path) -> Path:
    path = tmp_path / "s.db"
    res = _run("new", "cospar-2d", "--store", str(path), "--subject", "S01", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["session"] == 1
    assert _run("answer", "continue", "--store", str(path), "--session", "1").exit_code == 0
    return path


def test_new_next_answer_status_history_json(store: Path):
    s = ["--store", str(store), "--session", "1"]
    trial = json.loads(_run("next", *s, "--json").output)
    assert trial["trial"] == 2 and trial["pairs"] == [[1, 0]]
    out = json.loads(_run("answer", "B", *s, "--trial", "2", "--json").output)
    assert out["recorded"] and out["kind"] == "preference"
    assert _run("answer", "tie", *s).exit_code == 0
    assert _run("skip", *s).exit_code == 0
    status = json.loads(_run("status", *s, "--json").output)
    assert status["trials_answered"] == 2 and status["open_trial"] == 5
    undo = json.loads(_run("undo", *s, "--json").output)
    assert undo["trial"] == 4
    hist = json.loads(_run("history", *s, "--json").output)
    assert [h["text"] for h in hist] == ["continue", "B", "no preference", "skip"]
    assert [h["undone"] for h in hist] == [False, False, False, True]
    assert _run("restore", str(hist[-1]["event"]), *s).exit_code == 0
    assert json.loads(_run("status", *s, "--json").output)["open_trial"] == 5
    sessions = json.loads(_run("sessions", "--store", str(store), "--json").output)
    assert sessions[0]["subject"] == "S01"


def test_same_token_twice_records_once(store: Path):
    s = ["--store", str(store), "--session", "1", "--json"]
    first = json.loads(_run("answer", "A", *s, "--trial", "2", "--token", "k").output)
    again = json.loads(_run("answer", "A", *s, "--trial", "2", "--token", "k").output)
    assert first["recorded"] and not again["recorded"] and first["event"] == again["event"]


@pytest.mark.parametrize(
    "args",
    [
        ["next", "--session", "99"],
        ["answer", "A", "--session", "1", "--trial", "99"],
        ["answer", "A", "--session", "1", "--trial", "1"],
        ["answer", "more:nope", "--session", "1"],
        ["answer", "x1=1.5", "--session", "1"],
        ["answer", "{bad json", "--session", "1"],
        ["answer", "maybe", "--session", "1"],
        ["restore", "12345", "--session", "1"],
        ["export", "--out", "../escape.csv", "--root", "."],
        ["export", "--out", "/tmp/elsewhere/x.csv", "--root", "."],
        ["next", "--session", "1", "--controller-dir", "/nonexistent/folder"],
        ["autopilot", "--session", "1", "--trials", "3", "--subject", "exo:x"],
    ],
)
def test_bad_input_exits_2_with_a_message_and_leaves_the_store_unchanged(
    store: Path, args: list[str], monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.chdir(store.parent)
    before = _events(store)
    res = _run(*args[:1], *args[1:], "--store", str(store))
    assert res.exit_code == 2, res.output
    assert "error" in res.output
    assert _events(store) == before


def test_export_csv_is_tidy_and_equals_the_frame(store: Path, tmp_path: Path):
    s = ["--store", str(store), "--session", "1"]
    for choice in ("A", "tie", "more:x1", "B"):
        res = _run("answer", choice, *s)
        if res.exit_code == 2:  # x1 at its upper bound: suggest less instead
            assert _run("answer", "less:x1:lot", *s).exit_code == 0
    _run("undo", *s)
    out = tmp_path / "out" / "rows.csv"
    out.parent.mkdir()
    res = _run(
        "export", "--store", str(store), "--out", str(out), "--root", str(out.parent), "--json"
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["out"] == str(out.resolve())
    frame = pd.read_csv(out)
    expected = SessionService(store).export_frame()
    assert list(frame.columns) == list(expected.columns)
    assert frame["event"].tolist() == expected["event"].tolist()
    assert frame["undone"].tolist() == expected["undone"].tolist()
    assert frame["undone"].sum() == 1
    assert {"subject", "session", "trial", "time", "x1", "x2", "answer", "kind"} <= set(frame)


def test_autopilot_reaches_n_answered_trials_and_a_rerun_carries_on(store: Path):
    s = ["--store", str(store), "--session", "1"]
    res = _run("autopilot", *s, "--trials", "4", "--subject", "cospar-2d:5", "--json")
    assert res.exit_code == 0, res.output
    lines = [json.loads(line) for line in res.output.splitlines()]
    acks = [x for x in lines if "ack" in x]
    assert acks and lines[-1]["done"]["trials_answered"] == 4
    res = _run("autopilot", *s, "--trials", "6", "--subject", "cospar-2d:5", "--json")
    done = json.loads(res.output.splitlines()[-1])["done"]
    assert done["trials_answered"] == 6


def test_interactive_run_records_keys_and_quits(store: Path):
    s = ["--store", str(store), "--session", "1"]
    res = _run("run", *s, input="a\nn\nu\nb\nh\nq\n")
    assert res.exit_code == 0, res.output
    hist = SessionService(store).history(1)
    assert [h["text"] for h in hist] == ["continue", "A", "no preference", "B"]
    assert [h["undone"] for h in hist] == [False, False, True, False]


@pytest.mark.parametrize(
    "args",
    [
        ["status", "--session", "1"],
        ["answer", "A", "--session", "1"],
        ["export", "--out", "rows.csv"],
        ["serve"],
    ],
)
def test_a_missing_store_is_refused_and_not_created(tmp_path: Path, args: list[str]):
    missing = tmp_path / "typo.db"
    res = _run(*args, "--store", str(missing))
    assert res.exit_code == 2, res.output
    assert "no session store at" in res.output
    assert not missing.exists()
