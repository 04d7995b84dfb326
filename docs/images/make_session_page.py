"""Regenerate docs/images/session-page.png: the session page of an autopilot session.

Run from the repository root (needs the session and robots extras and a Chromium)::

    OMP_NUM_THREADS=1 python docs/images/make_session_page.py [/usr/bin/chromium]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from PIL import Image
from playwright.sync_api import sync_playwright

from prefopt.session.autopilot import run_autopilot
from prefopt.session.service import SessionService
from prefopt.session.web import create_app
from prefopt.session.web.server import serve_in_thread

OUT = Path(__file__).with_name("session-page.png")


def main(chromium: str = "/usr/bin/chromium") -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "store.db"
        with SessionService(store) as service:
            sid = service.new_session("exo-gait", "S01")["session"]
            service.new_session("cospar-2d", "S02")
            run_autopilot(service, sid, "exo:0", 12)
            for i in range(20):  # stop on a trial that asks a question
                trial = service.open_trial(sid)
                if trial["pairs"]:
                    break
                service.answer(sid, trial["trial"], {"kind": "continue"}, f"docs-{i:04d}")
            last = service.history(sid)[-1]
            service.undo(sid)
            service.restore(sid, last["event"])
            with serve_in_thread(create_app(store, service=service)) as url, sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, headless=True)
                page = browser.new_page(viewport={"width": 1180, "height": 900})
                page.goto(f"{url}/sessions/{sid}")
                page.wait_for_selector("svg.slice")
                raw = Path(tmp) / "raw.png"
                page.screenshot(path=raw)
                browser.close()
        image = Image.open(raw).convert("RGB").quantize(colors=96, method=Image.Quantize.MEDIANCUT)
        image.save(OUT, optimize=True)
    print(f"wrote {OUT} ({OUT.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main(*sys.argv[1:])
