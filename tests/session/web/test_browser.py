"""A real browser: headless Chromium clicks through a session served by uvicorn.

The page is checked against the store after every step through a second
:class:`SessionService` on the same file (what a person sees is what the log
holds). Screenshots go to the test's temporary folder.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect

from prefopt.session.service import SessionService
from prefopt.session.web import create_app
from prefopt.session.web.pages import HISTORY_SHOWN
from prefopt.session.web.server import serve_in_thread

from .conftest import chromium_or_skip

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]

SID = 1


@pytest.fixture
def live(store_path: Path) -> Iterator[str]:
    """The page of ``store_path`` served on a free loopback port (stopped at the end)."""
    with SessionService(store_path) as service, serve_in_thread(
        create_app(store_path, service=service, allowed_hosts=["127.0.0.1"])
    ) as url:
        yield url


@pytest.fixture
def store(store_path: Path) -> Iterator[SessionService]:
    """A second connection to the store, to read what the server recorded."""
    with SessionService(store_path) as reader:
        yield reader


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def check_page_against_store(page: Page, store: SessionService) -> dict:
    """Assert that the page shows the store's open trial, counts, gaits and history."""
    status = store.status(SID)
    trial = store.open_trial(SID)
    expect(page.locator("#trial-number")).to_have_text(str(status["open_trial"]))
    expect(page.locator("#trials-answered")).to_have_text(str(status["trials_answered"]))
    order = trial["pairs"][0] if trial["pairs"] else list(range(trial["num_new"]))
    gaits = page.locator("article.gait")
    expect(gaits).to_have_count(len(order))
    for card, index in zip(gaits.all(), order):
        for p in trial["parameters"]:
            row = card.locator(f'tr[data-parameter="{p["name"]}"]')
            expect(row.locator("td.value")).to_have_text(_fmt(trial["actions"][index][p["name"]]))
            expect(row.locator("td.unit")).to_have_text(p["unit"])
    if "coactive" in trial["answers"]:
        new = trial["actions"][0]  # a coactive suggestion is about the new action
        for p in trial["parameters"]:
            at_lower = new[p["name"]] <= p["lower"] + 1e-9
            less = page.locator(f'button[data-parameter="{p["name"]}"][data-direction="less"]')
            for button in less.all():
                if at_lower:
                    expect(button).to_be_disabled()
                else:
                    expect(button).to_be_enabled()
    history = store.history(SID)[-HISTORY_SHOWN:]
    undo = page.get_by_role("button", name="Undo last")
    active = any(not e["undone"] for e in history)
    if active:
        expect(undo).to_be_enabled()
    else:
        expect(undo).to_be_disabled()
    items = page.locator("#history-list li[data-event]")
    expect(items).to_have_count(len(history))
    if history:  # newest first
        expect(items.first).to_have_attribute("data-event", str(history[-1]["event"]))
    undone = [str(e["event"]) for e in history if e["undone"]]
    expect(page.locator("#history-list li.undone")).to_have_count(len(undone))
    rec = store.recommendation(SID)
    for name, value in rec["action"].items():
        cell = page.locator(f'#recommendation tr[data-parameter="{name}"] td.value')
        expect(cell).to_have_text(_fmt(value))
    expect(page.locator("svg.slice")).to_have_count(len(trial["parameters"]))
    return trial


def _after(page: Page, version: str) -> None:
    """Wait until the panel shows a history other than ``version`` (the click went through)."""
    expect(page.locator("#panel")).not_to_have_attribute("data-version", version)
    expect(page.locator("#panel")).to_have_attribute("aria-busy", "false")


def test_a_session_clicked_through_in_chromium_matches_the_store(
    page: Page, live: str, store: SessionService, tmp_path: Path
):
    page.set_default_timeout(15_000)
    page.goto(live + "/sessions")
    expect(page.locator('article[data-subject="S01"]')).to_be_visible()
    page.get_by_role("link", name="open").click()
    expect(page.locator("#panel")).to_be_visible()
    done = {
        "tie": False, "coactive": False, "undo": False, "reload": False, "double": False,
        "keyboard": False,
    }  # fmt: skip
    shots = 0
    for step in range(40):
        trial = check_page_against_store(page, store)
        answered = store.status(SID)["trials_answered"]
        if answered >= 10 and all(done.values()):
            break
        version = page.locator("#panel").get_attribute("data-version") or ""
        before = len(store.history(SID))
        grow = 1  # every answer adds one history entry; undo marks one instead
        if "continue" in trial["answers"]:
            page.get_by_role("button", name="Walked: next").click()
        elif answered == 2 and not done["tie"]:
            page.get_by_role("button", name="No preference").click()
            _after(page, version)
            assert store.history(SID)[-1]["answer"] == {"kind": "tie"}
            done["tie"] = True
        elif answered == 3 and not done["coactive"]:
            button = page.locator('button[data-kind="coactive"][data-size="lot"]:enabled').first
            parameter = button.get_attribute("data-parameter")
            direction = button.get_attribute("data-direction")
            button.click()
            _after(page, version)
            last = store.history(SID)[-1]["answer"]
            assert last == {
                "kind": "coactive", "parameter": parameter, "direction": direction, "size": "lot"
            }  # fmt: skip
            done["coactive"] = True
        elif answered == 5 and not done["undo"]:
            last = store.history(SID)[-1]
            page.get_by_role("button", name="Undo last").click()
            _after(page, version)
            undone = [e["undone"] for e in store.history(SID) if e["event"] == last["event"]]
            assert undone == [True]
            assert store.status(SID)["open_trial"] == last["trial"]  # its trial is open again
            expect(page.locator("#history-list li.undone")).to_have_count(1)
            page.screenshot(path=tmp_path / "after-undo.png", full_page=True)
            shots += 1
            done["undo"] = True
            grow = 0
        elif answered == 6 and not done["reload"]:
            page.reload()
            expect(page.locator("#panel")).to_be_visible()
            done["reload"] = True
            continue  # the loop checks the reloaded page against the store
        elif answered == 7 and not done["double"]:
            page.get_by_role("button", name="B is better").dblclick()
            _after(page, version)
            check_page_against_store(page, store)
            assert len(store.history(SID)) == before + 1  # the double click recorded once
            check_page_against_store(page, store)
            assert store.status(SID)["trials_answered"] == 8
            done["double"] = True
        elif step % 4 == 0 or (answered >= 9 and not done["keyboard"]):
            page.keyboard.press("a")  # the keyboard shortcut of "A is better"
            _after(page, version)
            assert store.history(SID)[-1]["answer"] == {"kind": "preference", "winner": 0}
            done["keyboard"] = True
        else:
            label = "A is better" if step % 2 else "B is better"
            page.get_by_role("button", name=label).click()
        _after(page, version)
        assert len(store.history(SID)) == before + grow
        if step % 5 == 0:
            page.screenshot(path=tmp_path / f"step-{step:02d}.png")
            shots += 1
    else:
        pytest.fail(f"did not reach 10 answered trials with every control used: {done}")
    page.screenshot(path=tmp_path / "final.png", full_page=True)
    assert store.status(SID)["trials_answered"] >= 10
    assert shots >= 2 and (tmp_path / "final.png").stat().st_size > 0


def test_a_second_page_answering_a_closed_trial_is_told_and_records_nothing(
    page: Page, live: str, store: SessionService
):
    page.set_default_timeout(15_000)
    other = page.context.new_page()
    other.set_default_timeout(15_000)
    for p in (page, other):
        p.goto(f"{live}/sessions/{SID}")
    page.get_by_role("button", name="Walked: next").click()
    _after(page, page.locator("#panel").get_attribute("data-version") or "")
    before = store.history(SID)
    other.get_by_role("button", name="Walked: next").click()
    expect(other.locator("#message")).to_contain_text("is closed")
    assert store.history(SID) == before
    check_page_against_store(other, store)  # the refused page shows the store's state again


def test_restore_brings_an_undone_answer_back_and_the_picker_switches_sessions(
    page: Page, live: str, store: SessionService
):
    page.set_default_timeout(15_000)
    other = store.new_session("cospar-2d", "S02")["session"]
    page.goto(f"{live}/sessions/{SID}")
    version = page.locator("#panel").get_attribute("data-version") or ""
    page.keyboard.press("c")  # "Walked: next"
    _after(page, version)
    event = store.history(SID)[-1]["event"]
    version = page.locator("#panel").get_attribute("data-version") or ""
    page.get_by_role("button", name="Undo last").click()
    _after(page, version)
    assert store.history(SID)[-1]["undone"] is True
    version = page.locator("#panel").get_attribute("data-version") or ""
    page.locator(f'#history-list li[data-event="{event}"]').get_by_role(
        "button", name="restore"
    ).click()
    _after(page, version)
    assert store.history(SID)[-1]["undone"] is False
    check_page_against_store(page, store)
    page.get_by_label("subject and session").select_option(str(other))
    expect(page).to_have_url(f"{live}/sessions/{other}")
    expect(page.locator("#subject")).to_have_text("S02")
    expect(page.locator("#trial-number")).to_have_text(str(store.status(other)["open_trial"]))


def test_a_token_protected_page_works_once_opened_with_its_token(
    page: Page, store_path: Path, store: SessionService
):
    token = "browser-token-0123456789"
    page.set_default_timeout(15_000)
    with SessionService(store_path) as service, serve_in_thread(
        create_app(store_path, service=service, token=token)
    ) as url:
        refused = page.goto(f"{url}/sessions/{SID}")
        assert refused is not None and refused.status == 401
        page.goto(f"{url}/sessions/{SID}?token={token}")
        assert "token=" not in page.url  # the token moved into an HttpOnly cookie
        version = page.locator("#panel").get_attribute("data-version") or ""
        page.get_by_role("button", name="Walked: next").click()
        _after(page, version)
        assert [e["kind"] for e in store.history(SID)] == ["continue"]
        check_page_against_store(page, store)


@pytest.mark.parametrize("ci", [None, "true"])
def test_missing_chromium_skips_locally_and_fails_under_ci(ci, monkeypatch):
    monkeypatch.setenv("PREFOPT_CHROMIUM", "/nonexistent/chromium")
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    expected = pytest.skip.Exception if ci is None else pytest.fail.Exception
    with pytest.raises(expected, match="install it: apt-get install -y chromium"):
        chromium_or_skip()
