"""The session service: trials, answers, undo/restore, replay, export, bad input, concurrency."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pandas as pd
import pytest
import torch

from prefopt.exceptions import InputDataError
from prefopt.session.autopilot import run_autopilot
from prefopt.session.errors import SessionConflictError, SessionNotFoundError
from prefopt.session.replay import replay_session
from prefopt.session.service import SessionService
from prefopt.session.store import EventStore


def _dump(path: Path) -> list[tuple]:
    svc = SessionService(path)
    rows = svc.store.conn.execute("SELECT * FROM events ORDER BY id").fetchall()
    svc.close()
    return rows


@pytest.fixture
def svc(tmp_path: Path):
    service = SessionService(tmp_path / "s.db")
    yield service
    service.close()


def _answer_open(svc: SessionService, sid: int, answer: dict, token: str) -> dict:
    return svc.answer(sid, svc.open_trial(sid)["trial"], answer, token)


def test_first_cospar_trial_asks_nothing_and_accepts_continue(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    t = svc.open_trial(sid)
    assert t["trial"] == 1 and t["pairs"] == [] and t["answers"][0] == "continue"
    assert set(t["actions"][0]) == {"x1", "x2"} and t["parameters"][0]["name"] == "x1"
    with pytest.raises(InputDataError, match="does not accept"):
        svc.answer(sid, 1, {"kind": "preference", "winner": 0}, "t0")
    out = svc.answer(sid, 1, {"kind": "continue"}, "t1")
    assert out["recorded"] and out["open_trial"] == 2
    t2 = svc.open_trial(sid)
    assert t2["pairs"] == [[1, 0]] and t2["actions"][1] == t["actions"][0]
    assert "preference" in t2["answers"] and "tie" in t2["answers"]


def test_undo_reopens_the_trial_and_restore_closes_it(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    before = svc.open_trial(sid)
    out = _answer_open(svc, sid, {"kind": "preference", "winner": 1}, "b")
    assert svc.status(sid)["trials_answered"] == 1
    undo = svc.undo(sid)
    assert undo["undone"] == out["event"] and undo["open_trial"] == 2
    again = svc.open_trial(sid)
    assert again["event"] == before["event"] and again["actions"] == before["actions"]
    assert svc.status(sid)["trials_answered"] == 0
    hist = svc.history(sid)
    assert [h["undone"] for h in hist] == [False, True]
    restored = svc.restore(sid, out["event"])
    assert restored["open_trial"] == 3 and svc.status(sid)["trials_answered"] == 1
    assert [h["undone"] for h in svc.history(sid)] == [False, False]
    with pytest.raises(SessionConflictError, match="not undone"):
        svc.restore(sid, out["event"])
    with pytest.raises(SessionNotFoundError):
        svc.restore(sid, 10_000)


def test_restore_refused_when_the_trial_was_answered_again(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    first = _answer_open(svc, sid, {"kind": "preference", "winner": 1}, "b")
    svc.undo(sid)
    _answer_open(svc, sid, {"kind": "preference", "winner": 0}, "c")
    with pytest.raises(SessionConflictError, match="another answer"):
        svc.restore(sid, first["event"])


def test_nothing_to_undo_is_a_conflict(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    with pytest.raises(SessionConflictError, match="no answer to undo"):
        svc.undo(sid)


def _mixed_session(svc: SessionService, config: str, subject: str | None, n: int) -> int:
    sid = svc.new_session(config, "S01")["session"]
    if subject is not None:
        run_autopilot(svc, sid, subject, n // 2)
    k = 0
    while svc.status(sid)["trials_answered"] < n:
        t = svc.open_trial(sid)
        if not t["pairs"]:
            ans: dict = {"kind": "continue"}
        elif k % 7 == 3:
            ans = {"kind": "tie"}
        elif k % 7 == 5:
            ans = {"kind": "skip"}
        elif k % 7 == 6:
            p = t["parameters"][k % len(t["parameters"])]
            x = t["actions"][0][p["name"]]
            ans = {
                "kind": "coactive",
                "parameter": p["name"],
                "direction": "less" if x > (p["lower"] + p["upper"]) / 2 else "more",
            }
        else:
            ans = {"kind": "preference", "winner": k % 2}
        svc.answer(sid, t["trial"], ans, f"m{k}")
        if k % 9 == 8:
            undone = svc.undo(sid)
            if k % 2:
                svc.restore(sid, undone["undone"])
        k += 1
    return sid


@pytest.mark.parametrize("config, subject", [("cospar-2d", "cospar-2d:7"), ("exo-gait", None)])
def test_replay_reproduces_the_live_proposals_bit_for_bit(tmp_path: Path, config, subject):
    live = SessionService(tmp_path / "s.db")
    sid = _mixed_session(live, config, subject, 16)
    stored = [e.payload for e in live.store.events(sid) if e.type == "proposal"]
    live.close()
    fresh = SessionService(tmp_path / "s.db")
    result = replay_session(fresh, sid)
    assert result["identical"], result["mismatches"]
    assert result["proposals"] == len(stored) >= 16
    # and a fresh service resumes with the same open trial as the live one left
    assert fresh.open_trial(sid)["event"] == max(
        e.id for e in fresh.store.events(sid) if e.type == "proposal"
    )
    fresh.close()


def test_ties_are_recorded_with_weight_zero_and_coactive_with_its_kind(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    _answer_open(svc, sid, {"kind": "tie"}, "b")
    _answer_open(svc, sid, {"kind": "preference", "winner": 0}, "c")
    t = svc.open_trial(sid)
    direction = "more" if t["actions"][0]["x1"] < 0.5 else "less"
    svc.answer(
        sid, t["trial"], {"kind": "coactive", "parameter": "x1", "direction": direction}, "d"
    )
    model = svc.model_at(sid)
    assert model.weights.tolist() == [0.0, 1.0, 1.0]
    assert model.kinds.tolist() == [0, 0, 1]
    assert svc.model_at(sid, trial=3).weights.tolist() == [0.0]
    assert svc.status(sid)["trials_answered"] == 3


def test_model_at_refuses_a_trial_past_the_open_one(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    _answer_open(svc, sid, {"kind": "preference", "winner": 0}, "b")
    open_trial = svc.status(sid)["open_trial"]
    whole = svc.model_at(sid)
    at_open = svc.model_at(sid, trial=open_trial)  # every answer before the open trial
    assert torch.equal(at_open.comparisons, whole.comparisons)
    for bad in (open_trial + 1, 10**9, 0):
        with pytest.raises(InputDataError, match="trial"):
            svc.model_at(sid, trial=bad)


def test_export_rows_equal_the_log(svc: SessionService, tmp_path: Path):
    sid = _mixed_session(svc, "cospar-2d", None, 10)
    other = svc.new_session("cospar-2d", "S02")["session"]
    _answer_open(svc, other, {"kind": "continue"}, "z")
    frame = svc.export_frame()
    hist = svc.history(sid) + svc.history(other)
    assert len(frame) == len(hist)
    assert frame["event"].tolist() == [h["event"] for h in hist]
    assert frame["undone"].tolist() == [h["undone"] for h in hist]
    assert frame["kind"].tolist() == [h["kind"] for h in hist]
    assert frame["x1"].tolist() == [h["actions"][0]["x1"] for h in hist]
    assert set(frame["subject"]) == {"S01", "S02"}
    assert list(frame.columns[:5]) == ["subject", "session", "trial", "event", "time"]
    path = tmp_path / "out.csv"
    frame.to_csv(path, index=False)
    back = pd.read_csv(path)
    assert back["event"].tolist() == frame["event"].tolist()
    assert svc.export_frame(other)["session"].unique().tolist() == [other]


def test_recommendation_and_slices_cover_every_parameter(svc: SessionService):
    sid = _mixed_session(svc, "exo-gait", None, 6)
    rec = svc.recommendation(sid)
    cfg = svc.config(sid)
    assert set(rec["action"]) == set(cfg.parameter_names) and rec["std"] > 0
    sl = svc.posterior_slices(sid, points=12)
    assert [s["name"] for s in sl["slices"]] == list(cfg.parameter_names)
    for s, p in zip(sl["slices"], cfg.parameters):
        assert len(s["x"]) == len(s["mean"]) == len(s["std"]) == min(p.grid_size, 12)
        assert p.lower <= min(s["x"]) and max(s["x"]) <= p.upper
        assert s["at"] == rec["action"][p.name]


def test_controller_files_hold_each_trials_action(tmp_path: Path):
    out = tmp_path / "ctrl"
    out.mkdir()
    svc = SessionService(tmp_path / "s.db", controller_dir=out)
    sid = svc.new_session("exo-gait", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    t2 = svc.open_trial(sid)
    files = sorted(p.name for p in out.iterdir())
    assert files == [f"session-{sid}-trial-0001.json", f"session-{sid}-trial-0002.json"]
    data = json.loads((out / files[1]).read_text())
    assert data["trial"] == 2 and data["execute"] == t2["actions"][:1]
    svc.close()
    with pytest.raises(InputDataError, match="does not exist"):
        SessionService(tmp_path / "s.db", controller_dir=tmp_path / "missing")


@pytest.mark.parametrize(
    "call, error",
    [
        (lambda s, sid: s.open_trial(sid + 100), SessionNotFoundError),
        (lambda s, sid: s.answer(sid, 99, {"kind": "tie"}, "x"), SessionNotFoundError),
        (lambda s, sid: s.answer(sid, 1, {"kind": "tie"}, "x"), SessionConflictError),
        (lambda s, sid: s.answer(sid, 2, {"kind": "preference", "winner": 2}, "x"), InputDataError),
        (
            lambda s, sid: s.answer(sid, 2, {"kind": "preference", "winner": 1.0}, "x"),
            InputDataError,
        ),
        (lambda s, sid: s.answer(sid, 2, {"kind": "love"}, "x"), InputDataError),
        (lambda s, sid: s.answer(sid, 2, ["tie"], "x"), InputDataError),  # type: ignore[arg-type]
        (lambda s, sid: s.answer(sid, 2, {"kind": "tie", "extra": 1}, "x"), InputDataError),
        (lambda s, sid: s.answer(sid, 2, {"kind": "tie"}, ""), InputDataError),
        (
            lambda s, sid: s.answer(
                sid, 2, {"kind": "coactive", "parameter": "nope", "direction": "more"}, "x"
            ),
            InputDataError,
        ),
        (
            lambda s, sid: s.answer(
                sid, 2, {"kind": "coactive", "parameter": "x1", "value": 1.5}, "x"
            ),
            InputDataError,
        ),
        (lambda s, sid: s.undo(sid + 100), SessionNotFoundError),
    ],
)
def test_bad_input_raises_and_leaves_the_store_unchanged(tmp_path: Path, call, error):
    svc = SessionService(tmp_path / "s.db")
    sid = svc.new_session("cospar-2d", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "first")
    svc.open_trial(sid)
    before = _dump(tmp_path / "s.db")
    with pytest.raises(error):
        call(svc, sid)
    assert _dump(tmp_path / "s.db") == before
    svc.close()


def test_coactive_past_a_bound_is_refused(svc: SessionService):
    sid = svc.new_session("cospar-2d", "S01")["session"]
    t = svc.open_trial(sid)
    for name in ("x1", "x2"):
        x = t["actions"][0][name]
        if x in (0.0, 1.0):
            d = "less" if x == 0.0 else "more"
            with pytest.raises(InputDataError, match="bound"):
                svc.answer(sid, 1, {"kind": "coactive", "parameter": name, "direction": d}, "t")
    with pytest.raises(InputDataError, match="outside its bounds"):
        svc.answer(sid, 1, {"kind": "coactive", "parameter": "x1", "value": -0.1}, "t")


def test_two_clients_answering_the_open_trial_record_one_answer(tmp_path: Path):
    a = SessionService(tmp_path / "s.db")
    sid = a.new_session("cospar-2d", "S01")["session"]
    _answer_open(a, sid, {"kind": "continue"}, "first")
    b = SessionService(tmp_path / "s.db")
    trial = b.open_trial(sid)["trial"]
    barrier = threading.Barrier(2)
    results: list[object] = []

    def client(svc: SessionService, winner: int) -> None:
        barrier.wait()
        try:
            results.append(
                svc.answer(sid, trial, {"kind": "preference", "winner": winner}, f"client-{winner}")
            )
        except SessionConflictError as err:
            results.append(err)

    threads = [threading.Thread(target=client, args=(s, w)) for s, w in ((a, 0), (b, 1))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    ok = [r for r in results if isinstance(r, dict)]
    assert len(ok) == 1 and len(results) == 2
    answers = [e for e in a.store.events(sid) if e.type == "answer" and e.trial == trial]
    assert len(answers) == 1
    # the same token again (a retry, a double click) records nothing and says so
    winner = answers[0].payload["winner"]
    again = b.answer(sid, trial, {"kind": "preference", "winner": winner}, f"client-{winner}")
    assert again["recorded"] is False and again["event"] == answers[0].id
    # a stale token (used for another answer) is refused
    with pytest.raises(SessionConflictError, match="already used"):
        b.answer(sid, trial + 1, {"kind": "tie"}, f"client-{winner}")
    a.close()
    b.close()


def test_second_serve_lease_of_a_session_is_refused(tmp_path: Path):
    a, b = SessionService(tmp_path / "s.db"), SessionService(tmp_path / "s.db")
    sid = a.new_session("cospar-2d", "S01")["session"]
    with (
        a.serving(sid),
        pytest.raises(SessionConflictError, match="already served"),
        b.serving(sid),
    ):
        pass
    with b.serving(sid):
        pass
    a.close()
    b.close()


def test_proposals_do_not_touch_the_global_rng(svc: SessionService):
    state = torch.random.get_rng_state()
    sid = svc.new_session("exo-gait", "S01")["session"]
    _answer_open(svc, sid, {"kind": "continue"}, "a")
    svc.open_trial(sid)
    assert torch.equal(torch.random.get_rng_state(), state)


def test_history_last_gives_the_newest_responses(svc: SessionService):
    sid = _mixed_session(svc, "cospar-2d", None, 6)
    full = svc.history(sid)
    assert svc.history(sid, last=3) == full[-3:]
    assert svc.history(sid, last=0) == []
    assert svc.history(sid, last=10_000) == full
    with pytest.raises(InputDataError):
        svc.history(sid, last=-1)


def test_a_proposal_computed_while_another_process_changes_the_log_is_recomputed(
    tmp_path: Path,
):
    a = SessionService(tmp_path / "s.db")
    sid = a.new_session("cospar-2d", "S01")["session"]
    _answer_open(a, sid, {"kind": "continue"}, "a1")
    _answer_open(a, sid, {"kind": "preference", "winner": 0}, "a2")
    third = a.open_trial(sid)
    other = EventStore(tmp_path / "s.db")  # another process that dies before proposing
    ev, _ = other.append(sid, "answer", third["trial"], {"kind": "preference", "winner": 0})
    engine = a._get(sid).engine
    real = engine.propose
    calls = []

    def interleaved(active, trial):
        calls.append(trial)
        if len(calls) == 1:  # meanwhile: undo that answer and answer the other way
            assert ev is not None
            other.append(sid, "undo", third["trial"], {"target": ev.id})
            other.append(sid, "answer", third["trial"], {"kind": "preference", "winner": 1})
        return real(active, trial)

    engine.propose = interleaved  # type: ignore[method-assign]
    fourth = a.open_trial(sid)
    assert fourth["trial"] == third["trial"] + 1 and len(calls) == 2
    assert replay_session(SessionService(tmp_path / "s.db"), sid)["identical"]
    a.close()
    other.close()


def test_duel_schedule_n2_b0_asks_about_two_new_actions(tmp_path: Path):
    path = tmp_path / "duel.toml"
    path.write_text(
        'name = "duel"\nseed = 5\n[strategy]\nkind = "linecospar"\nn = 2\nb = 0\n'
        '[model]\npreset = "linecospar"\n'
        '[[parameters]]\nname = "a"\nlower = 0\nupper = 1\nstep = 0.05\n'
        '[[parameters]]\nname = "b"\nunit = "s"\nlower = 1\nupper = 3\nstep = 0.1\n'
    )
    svc = SessionService(tmp_path / "s.db")
    sid = svc.new_session(path, "S01")["session"]
    for k in range(6):
        t = svc.open_trial(sid)
        assert len(t["actions"]) == 2 and t["num_new"] == 2
        ans = {"kind": "preference", "winner": k % 2} if t["pairs"] else {"kind": "continue"}
        assert t["pairs"] in ([[0, 1]], [])
        svc.answer(sid, t["trial"], ans, f"d{k}")
    assert all(1 <= a["b"] <= 3 for h in svc.history(sid) for a in h["actions"])
    assert replay_session(SessionService(tmp_path / "s.db"), sid)["identical"]
    svc.close()
