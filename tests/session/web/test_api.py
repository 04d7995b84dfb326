"""The JSON API over a real store: the normal flow; a refused request leaves the store unchanged."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from prefopt.session.service import SessionService
from prefopt.session.web import create_app
from prefopt.session.web.api import history_version

from .conftest import dump_store

SID = 1


@pytest.fixture
def client(store_path: Path, service: SessionService):
    with TestClient(create_app(store_path, service=service)) as c:
        yield c


def _post(client: TestClient, path: str, body: Any):
    return client.post(path, json=body)


def _answer(trial: Any, answer: Any, token: Any = "tokBad001") -> dict[str, Any]:
    return {"trial": trial, "answer": answer, "token": token}


def _to_pair(client: TestClient) -> dict[str, Any]:
    """Answer "continue" until the open trial asks a question; returns that trial."""
    for i in range(10):
        trial = client.get(f"/api/sessions/{SID}/trial").json()
        if trial["pairs"]:
            return trial
        body = {"trial": trial["trial"], "answer": {"kind": "continue"}, "token": f"cont{i:06d}"}
        assert _post(client, f"/api/sessions/{SID}/answers", body).status_code == 200
    raise AssertionError("no trial with a pair after 10 'continue' answers")


def test_answer_is_recorded_durably_and_seen_by_another_connection(client, store_path):
    trial = _to_pair(client)
    body = _answer(trial["trial"], {"kind": "preference", "winner": 1}, "tokA0001")
    response = _post(client, f"/api/sessions/{SID}/answers", body)
    assert response.status_code == 200
    result = response.json()
    assert result["recorded"] is True and result["open_trial"] == trial["trial"] + 1
    status = client.get(f"/api/sessions/{SID}/status").json()
    with SessionService(store_path) as other:  # a second process's view of the file
        assert other.status(SID)["trials_answered"] == status["trials_answered"] == 1
        last = other.history(SID)[-1]
    assert last["answer"] == {"kind": "preference", "winner": 1} and last["token"] == "tokA0001"


def test_repeated_token_records_the_answer_once(client, store_path):
    trial = _to_pair(client)
    body = {"trial": trial["trial"], "answer": {"kind": "tie"}, "token": "tokTie001"}
    first = _post(client, f"/api/sessions/{SID}/answers", body).json()
    before = dump_store(store_path)
    again = _post(client, f"/api/sessions/{SID}/answers", body)
    assert again.status_code == 200
    assert again.json()["recorded"] is False and again.json()["event"] == first["event"]
    assert dump_store(store_path) == before


def test_undo_reopens_the_trial_and_restore_brings_the_answer_back(client):
    trial = _to_pair(client)
    body = _answer(trial["trial"], {"kind": "preference", "winner": 0}, "tokU0001")
    event = _post(client, f"/api/sessions/{SID}/answers", body).json()["event"]
    history = client.get(f"/api/sessions/{SID}/history").json()
    undone = _post(client, f"/api/sessions/{SID}/undo", {"version": history["version"]}).json()
    assert undone["undone"] == event and undone["open_trial"] == trial["trial"]
    status = client.get(f"/api/sessions/{SID}/status").json()
    assert status["trials_answered"] == 0 and status["open_trial"] == trial["trial"]
    answers = client.get(f"/api/sessions/{SID}/history").json()["answers"]
    assert [a["undone"] for a in answers if a["event"] == event] == [True]
    restored = _post(client, f"/api/sessions/{SID}/restore", {"event": event}).json()
    assert restored["restored"] == event
    assert client.get(f"/api/sessions/{SID}/status").json()["trials_answered"] == 1


def test_history_version_changes_with_every_answer_and_undo(client, service):
    versions = {client.get(f"/api/sessions/{SID}/history").json()["version"]}
    trial = _to_pair(client)
    versions.add(client.get(f"/api/sessions/{SID}/history").json()["version"])
    body = {"trial": trial["trial"], "answer": {"kind": "tie"}, "token": "tokV0001"}
    _post(client, f"/api/sessions/{SID}/answers", body)
    versions.add(client.get(f"/api/sessions/{SID}/history").json()["version"])
    _post(client, f"/api/sessions/{SID}/undo", {})
    now = client.get(f"/api/sessions/{SID}/history").json()["version"]
    versions.add(now)
    assert len(versions) == 4
    assert now == history_version(service.history(SID))


def test_read_routes_return_the_services_answers(client, service):
    trial = _to_pair(client)
    assert client.get(f"/api/sessions/{SID}/trial").json() == service.open_trial(SID)
    assert client.get(f"/api/sessions/{SID}/status").json() == service.status(SID)
    assert client.get("/api/sessions").json() == service.sessions()
    assert client.get(f"/api/sessions/{SID}/recommendation").json() == service.recommendation(SID)
    slices = client.get(f"/api/sessions/{SID}/posterior").json()["slices"]
    assert [s["name"] for s in slices] == [p["name"] for p in trial["parameters"]]
    assert all(len(s["x"]) == len(s["mean"]) == len(s["std"]) for s in slices)


def _closed_and_open(client: TestClient) -> tuple[int, int]:
    trial = _to_pair(client)
    body = _answer(trial["trial"], {"kind": "preference", "winner": 0}, "tokC0001")
    assert _post(client, f"/api/sessions/{SID}/answers", body).status_code == 200
    client.get(f"/api/sessions/{SID}/trial")  # propose the next trial before the dump
    return trial["trial"], trial["trial"] + 1


BAD_ANSWERS = [
    # (id, body builder(closed, open), status, fragment of the message)
    ("unknown-kind", lambda c, o: _answer(o, {"kind": "maybe"}), 422, "'kind' must be one of"),
    ("unknown-key", lambda c, o: _answer(o, {"kind": "tie", "x": 1}), 422, "unknown keys"),
    ("bad-winner", lambda c, o: _answer(o, {"kind": "preference", "winner": 2}), 422, "winner"),
    (
        "unknown-parameter",
        lambda c, o: _answer(o, {"kind": "coactive", "parameter": "knee", "direction": "more"}),
        422,
        "unknown parameter 'knee'",
    ),
    (
        "value-out-of-bounds",
        lambda c, o: _answer(o, {"kind": "coactive", "parameter": "step_length", "value": 9.0}),
        422,
        "outside its bounds",
    ),
    (
        "bad-direction",
        lambda c, o: _answer(o, {"kind": "coactive", "parameter": "step_width", "direction": "up"}),
        422,
        "'direction'",
    ),
    ("answer-not-object", lambda c, o: _answer(o, ["tie"]), 422, "answer"),
    ("trial-as-text", lambda c, o: _answer(str(o), {"kind": "tie"}), 422, "trial"),
    ("negative-trial", lambda c, o: _answer(-1, {"kind": "tie"}), 422, "trial"),
    ("missing-token", lambda c, o: {"trial": o, "answer": {"kind": "tie"}}, 422, "token"),
    ("bad-token", lambda c, o: _answer(o, {"kind": "tie"}, "a b;c"), 422, "token"),
    ("extra-field", lambda c, o: {**_answer(o, {"kind": "tie"}), "x": 1}, 422, "x"),
    ("closed-trial", lambda c, o: _answer(c, {"kind": "tie"}), 409, "is closed"),
    ("unknown-trial", lambda c, o: _answer(o + 5, {"kind": "tie"}), 404, "no trial"),
]


@pytest.mark.parametrize(
    ("build", "status", "fragment"),
    [pytest.param(b, s, f, id=i) for i, b, s, f in BAD_ANSWERS],
)
def test_refused_answer_gets_its_status_and_leaves_the_store_unchanged(
    client, store_path, build, status, fragment
):
    closed, open_ = _closed_and_open(client)
    before = dump_store(store_path)
    response = _post(client, f"/api/sessions/{SID}/answers", build(closed, open_))
    assert response.status_code == status, response.text
    payload = response.json()
    assert payload["status"] == status and fragment in payload["message"]
    assert dump_store(store_path) == before


@pytest.mark.parametrize(
    ("content", "content_type", "status", "fragment"),
    [
        (b'{"trial": 3, "answer": ', "application/json", 400, "valid JSON"),
        (b"\xff\xfe", "application/json", 400, "valid JSON"),
        (b'{"trial": 3}', "text/plain", 415, "application/json"),
        (b"trial=3", "application/x-www-form-urlencoded", 415, "application/json"),
        (b'{"pad": "' + b"x" * 20_000 + b'"}', "application/json", 413, "at most"),
        (b'{"answer": ' + b"[" * 7000 + b"]" * 7000 + b"}", "application/json", 400, "valid JSON"),
    ],
    ids=["truncated-json", "not-utf8", "text-plain", "form", "oversized", "nested-too-deep"],
)
def test_malformed_body_is_refused_and_leaves_the_store_unchanged(
    client, store_path, content, content_type, status, fragment
):
    _closed_and_open(client)
    before = dump_store(store_path)
    response = client.post(
        f"/api/sessions/{SID}/answers", content=content, headers={"Content-Type": content_type}
    )
    assert response.status_code == status, response.text
    assert fragment in response.json()["message"]
    assert dump_store(store_path) == before


def test_unknown_session_is_404_on_every_route(client, store_path):
    before = dump_store(store_path)
    for sid in ("7", "abc", "-1"):
        for path in ("status", "trial", "history", "recommendation", "posterior"):
            response = client.get(f"/api/sessions/{sid}/{path}")
            assert response.status_code == 404, (sid, path)
            assert "session" in response.json()["message"]
        body = _answer(1, {"kind": "tie"})
        assert _post(client, f"/api/sessions/{sid}/answers", body).status_code == 404
        assert _post(client, f"/api/sessions/{sid}/undo", {}).status_code == 404
    assert dump_store(store_path) == before


def test_undo_with_nothing_to_undo_is_409(client, store_path):
    before = dump_store(store_path)
    response = _post(client, f"/api/sessions/{SID}/undo", {})
    assert response.status_code == 409 and "no answer to undo" in response.json()["message"]
    assert dump_store(store_path) == before


def test_stale_history_version_refuses_a_second_undo(client, store_path):
    _closed_and_open(client)
    version = client.get(f"/api/sessions/{SID}/history").json()["version"]
    assert _post(client, f"/api/sessions/{SID}/undo", {"version": version}).status_code == 200
    before = dump_store(store_path)
    second = _post(client, f"/api/sessions/{SID}/undo", {"version": version})
    assert second.status_code == 409 and "changed since it was shown" in second.json()["message"]
    assert dump_store(store_path) == before


@pytest.mark.parametrize(
    ("event", "status", "fragment"),
    [(10_000, 404, "no answer event"), (None, 409, "not undone")],
    ids=["unknown-event", "not-undone"],
)
def test_refused_restore_leaves_the_store_unchanged(client, store_path, event, status, fragment):
    _closed_and_open(client)
    answers = client.get(f"/api/sessions/{SID}/history").json()["answers"]
    target = answers[-1]["event"] if event is None else event
    before = dump_store(store_path)
    response = _post(client, f"/api/sessions/{SID}/restore", {"event": target})
    assert response.status_code == status and fragment in response.json()["message"]
    assert dump_store(store_path) == before


def test_token_protected_app_refuses_requests_without_the_token(store_path, service):
    token = "k" * 24
    with TestClient(create_app(store_path, service=service, token=token)) as client:
        trial = client.get(f"/api/sessions/{SID}/trial", headers={"X-Prefopt-Token": token}).json()
        before = dump_store(store_path)
        body = _answer(trial["trial"], {"kind": "continue"}, "tokNoAuth1")
        refused = _post(client, f"/api/sessions/{SID}/answers", body)
        assert refused.status_code == 401
        assert client.get(f"/sessions/{SID}").status_code == 401
        assert dump_store(store_path) == before
        page = client.get(f"/sessions/{SID}?token={token}")  # sets the cookie, then redirects
        assert page.status_code == 200
        assert f'<span id="trial-number">{trial["trial"]}</span>' in page.text
        assert _post(client, f"/api/sessions/{SID}/answers", body).json()["recorded"] is True


def test_unknown_route_and_wrong_method_answer_in_the_error_shape(client, store_path):
    before = dump_store(store_path)
    missing = client.get("/api/nothing")
    assert missing.status_code == 404 and missing.json()["error"] == "NotFound"
    wrong = client.delete(f"/api/sessions/{SID}/answers")
    assert wrong.status_code == 405 and "DELETE is not allowed" in wrong.json()["message"]
    assert "allow" in wrong.headers
    assert dump_store(store_path) == before


def test_app_opened_from_a_path_closes_its_store_at_shutdown(store_path):
    app = create_app(store_path)
    with TestClient(app) as c:
        assert c.get(f"/api/sessions/{SID}/status").status_code == 200
    with pytest.raises(Exception, match="closed"):
        app.state.gateway.service.status(SID)
