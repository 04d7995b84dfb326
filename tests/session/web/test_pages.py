"""Server-rendered pages over a real store: picker, session page, panel, errors; ``serve``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import uvicorn
from fastapi.testclient import TestClient

from prefopt.session.service import SessionService
from prefopt.session.web import create_app
from prefopt.session.web import pages as pages_module
from prefopt.session.web.pages import describe_answer
from prefopt.session.web.server import serve

SID = 1


@pytest.fixture
def client(store_path: Path, service: SessionService):
    with TestClient(create_app(store_path, service=service)) as c:
        yield c


def _cells(html: str, css_class: str) -> list[str]:
    return re.findall(rf'<td class="{css_class}">([^<]*)</td>', html)


def test_session_page_shows_the_open_trial_with_values_and_units(client, service):
    trial = service.open_trial(SID)
    html = client.get(f"/sessions/{SID}").text
    assert f'<span id="trial-number">{trial["trial"]}</span>' in html
    names = [p["name"] for p in trial["parameters"]]
    shown = _cells(html, "value")
    walked = [f"{trial['actions'][0][n]:.4g}" for n in names]
    rec = [f"{service.recommendation(SID)['action'][n]:.4g}" for n in names]
    assert shown == walked + rec  # the gait to walk, then the recommendation
    units = _cells(html, "unit")
    assert units[: len(names)] == [p["unit"] for p in trial["parameters"]]
    assert html.count('<svg class="slice"') == len(names)
    assert 'data-kind="continue"' in html and 'data-kind="tie"' not in html  # nothing to compare


def test_panel_after_an_answer_shows_the_pair_and_the_history(client, service):
    for i in range(10):
        trial = service.open_trial(SID)
        if trial["pairs"]:
            break
        service.answer(SID, trial["trial"], {"kind": "continue"}, f"token-{i}")
    html = client.get(f"/sessions/{SID}/panel").text
    assert html.startswith('<section id="panel"')
    assert 'data-gait="A"' in html and 'data-gait="B"' in html
    assert 'data-kind="preference" data-winner="0"' in html and 'data-kind="tie"' in html
    history = service.history(SID)
    assert html.count("<li data-event=") == len(history)
    assert f'data-version="{client.get(f"/api/sessions/{SID}/history").json()["version"]}"' in html


def test_panel_defers_its_plots_to_their_own_fragment(client, service):
    names = [p["name"] for p in service.open_trial(SID)["parameters"]]
    panel = client.get(f"/sessions/{SID}/panel").text
    assert '<svg class="slice"' not in panel and 'id="plots" data-pending="1"' in panel
    plots = client.get(f"/sessions/{SID}/plots").text
    assert re.findall(r'<svg class="slice"[^>]* data-parameter="([^"]+)"', plots) == names
    assert client.get("/sessions/99/plots").status_code == 404


def test_page_lists_the_newest_answers_and_counts_the_others(client, service, monkeypatch):
    monkeypatch.setattr(pages_module, "HISTORY_SHOWN", 2)
    for i in range(4):
        trial = service.open_trial(SID)
        kind = "continue" if "continue" in trial["answers"] else "skip"
        service.answer(SID, trial["trial"], {"kind": kind}, f"hist-{i}")
    history = service.history(SID)
    html = client.get(f"/sessions/{SID}/panel").text
    shown = [int(e) for e in re.findall(r'<li data-event="(\d+)"', html)]
    assert shown == [e["event"] for e in reversed(history[-2:])]
    assert f"and {len(history) - 2} earlier answers" in html
    assert f'start="{len(history)}"' in html


def test_picker_lists_every_subject_and_session(client, service):
    service.new_session("cospar-2d", "S02")
    html = client.get("/sessions").text
    assert 'data-subject="S01"' in html and 'data-subject="S02"' in html
    assert 'href="/sessions/1"' in html and 'href="/sessions/2"' in html
    assert client.get("/").text == html  # no session given: the root is the picker


def test_root_opens_the_session_the_server_was_started_for(store_path, service):
    with TestClient(create_app(store_path, service=service, session_id=SID)) as c:
        response = c.get("/", follow_redirects=False)
        assert response.status_code == 303 and response.headers["location"] == f"/sessions/{SID}"


def test_server_of_one_session_serves_no_other(store_path, service):
    other = service.new_session("cospar-2d", "S02")["session"]
    before = service.history(other)
    with TestClient(create_app(store_path, service=service, session_id=SID)) as c:
        assert [s["session"] for s in c.get("/api/sessions").json()] == [SID]
        assert c.get(f"/api/sessions/{SID}/status").status_code == 200
        paths = (f"/api/sessions/{other}/trial", f"/sessions/{other}", f"/sessions/{other}/panel")
        for path in paths:
            response = c.get(path)
            assert response.status_code == 404
            assert f"serves session {SID} only" in response.text
        body = {"trial": 1, "answer": {"kind": "continue"}, "token": "other-session-1"}
        refused = c.post(f"/api/sessions/{other}/answers", json=body)
        assert refused.status_code == 404
        page = c.get(f"/sessions/{SID}").text
        assert f'<option value="{other}"' not in page  # the picker offers its session only
    assert service.history(other) == before


def test_unknown_session_page_is_a_404_page_with_the_message(client):
    response = client.get("/sessions/42")
    assert response.status_code == 404
    assert "text/html" in response.headers["content-type"]
    assert "session" in response.text and "42" in response.text


def test_static_files_are_served_without_network_dependencies(client):
    script = client.get("/static/session.js")
    css = client.get("/static/session.css")
    assert script.status_code == css.status_code == 200
    page = client.get(f"/sessions/{SID}").text
    assert "http://" not in page and "https://" not in page  # no CDN, nothing remote
    assert "http" not in script.text.replace("HttpError", "")


@pytest.mark.parametrize(
    ("answer", "text"),
    [
        ({"kind": "preference", "winner": 0}, "A better"),
        ({"kind": "preference", "winner": 1}, "B better"),
        ({"kind": "tie"}, "no preference"),
        (
            {"kind": "coactive", "parameter": "x", "direction": "more", "size": "lot"},
            "more x (a lot)",
        ),
        ({"kind": "coactive", "parameter": "x", "direction": "less"}, "less x (a little)"),
        ({"kind": "coactive", "parameter": "x", "value": 0.25}, "x = 0.25"),
        ({"kind": "continue"}, "walked"),
        ({"kind": "skip"}, "skip"),
    ],
)
def test_describe_answer(answer, text):
    assert describe_answer(answer) == text


def _run_recording(seen: dict):
    """A stand-in for ``uvicorn.Server.run`` that calls the app through a test client."""

    def run(self, sockets=None):
        seen["port"] = sockets[0].getsockname()[1]
        with TestClient(self.config.app) as c:
            url = f"/api/sessions/{SID}/status"
            seen["plain"] = c.get(url).status_code
            seen["with_token"] = c.get(url, headers={"X-Prefopt-Token": seen.get("token", "")})
            seen["loopback_host"] = c.get(url, headers={"Host": "127.0.0.1:8000"}).status_code
            seen["other_host"] = c.get(url, headers={"Host": "rebound.example"}).status_code

    return run


def test_serve_off_loopback_prints_a_token_that_the_app_requires(store_path, monkeypatch):
    seen: dict = {}
    monkeypatch.setattr(uvicorn.Server, "run", _run_recording(seen))
    lines: list[str] = []

    def echo(line: str) -> None:
        lines.append(line)
        match = re.search(r"\?token=([A-Za-z0-9_-]+)", line)
        if match:
            seen["token"] = match.group(1)

    serve(store_path, host="0.0.0.0", port=0, session_id=SID, echo=echo)
    assert "token" in seen and f":{seen['port']}/" in lines[0]
    assert seen["plain"] == 401 and seen["with_token"].status_code == 200


def test_serve_on_loopback_needs_no_token(store_path, monkeypatch):
    seen: dict = {}
    monkeypatch.setattr(uvicorn.Server, "run", _run_recording(seen))
    lines: list[str] = []
    serve(store_path, port=0, echo=lines.append)
    assert "token" not in lines[0] and f"127.0.0.1:{seen['port']}" in lines[0]
    assert seen["loopback_host"] == 200
    assert seen["other_host"] == 400  # no page of another site reaches it by DNS rebinding


def test_second_serve_of_the_same_session_is_refused(store_path, monkeypatch):
    from prefopt.session.errors import SessionConflictError

    def run_again(self, sockets=None):
        with pytest.raises(SessionConflictError):
            serve(store_path, port=0, session_id=SID, echo=lambda line: None)
        run_again.refused = True  # type: ignore[attr-defined]

    monkeypatch.setattr(uvicorn.Server, "run", run_again)
    serve(store_path, port=0, session_id=SID, echo=lambda line: None)
    assert getattr(run_again, "refused", False)
