// The session page's only script: post answers to the JSON API, then swap in the
// server-rendered panel. No framework, no network beyond this server.
(function () {
  "use strict";

  var tokens = {};   // open trial -> client token of its answer (reused by retries only)
  var busy = false;

  function panel() { return document.getElementById("panel"); }

  function newToken() {
    var bytes = new Uint8Array(16);
    window.crypto.getRandomValues(bytes);
    return Array.prototype.map.call(bytes, function (b) {
      return ("0" + b.toString(16)).slice(-2);
    }).join("");
  }

  function tokenFor(trial) {
    if (!tokens[trial]) { tokens[trial] = newToken(); }
    return tokens[trial];
  }

  function say(text, isError) {
    var box = document.getElementById("message");
    box.textContent = text || "";
    box.className = isError ? "error" : (text ? "info" : "");
  }

  function HttpError(status, message) { this.status = status; this.message = message; }

  function post(path, body) {
    return fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      credentials: "same-origin",
      body: JSON.stringify(body)
    }).then(function (response) {
      return response.json().catch(function () { return {}; }).then(function (data) {
        if (!response.ok) {
          throw new HttpError(response.status, data.message || ("HTTP " + response.status));
        }
        return data;
      });
    });
  }

  function refresh() {
    var p = panel();
    return fetch("/sessions/" + p.dataset.session + "/panel", { credentials: "same-origin" })
      .then(function (response) {
        if (!response.ok) { throw new HttpError(response.status, "HTTP " + response.status); }
        return response.text();
      })
      .then(function (html) {
        var holder = document.createElement("div");
        holder.innerHTML = html;
        var fresh = holder.querySelector("#panel");
        panel().replaceWith(fresh);
        document.title = "Trial " + fresh.dataset.trial + " · prefopt";
        loadPlots(fresh);
      });
  }

  // The posterior plots come after the panel, so the next trial shows without waiting
  // for them; plots of a panel that was replaced meanwhile are dropped.
  function loadPlots(shown) {
    var holder = shown.querySelector("#plots[data-pending]");
    if (!holder) { return; }
    fetch("/sessions/" + shown.dataset.session + "/plots", { credentials: "same-origin" })
      .then(function (response) { return response.ok ? response.text() : null; })
      .then(function (html) {
        if (html === null || panel() !== shown) { return; }
        var box = document.createElement("div");
        box.innerHTML = html;
        holder.replaceWith(box.querySelector("#plots"));
      })
      .catch(function () {});
  }

  function setBusy(on) {
    busy = on;
    var p = panel();
    p.setAttribute("aria-busy", on ? "true" : "false");
    p.querySelectorAll("button").forEach(function (b) {
      // A freshly rendered panel has no saved state: its buttons are as the server made them.
      if (on) { b.dataset.wasDisabled = b.disabled ? "1" : ""; b.disabled = true; }
      else if ("wasDisabled" in b.dataset) {
        b.disabled = b.dataset.wasDisabled === "1";
        delete b.dataset.wasDisabled;
      }
    });
  }

  function run(request, done) {
    if (busy) { return; }
    setBusy(true);
    say("saving…");
    request()
      .then(function (data) {
        done(data, null);
        return refresh().then(function () { say(""); });
      })
      .catch(function (err) {
        done(null, err);
        var msg = err instanceof HttpError ? err.message : "no answer from the server (" + err + "): try again";
        return refresh().catch(function () {}).then(function () { say(msg, true); });
      })
      .then(function () { setBusy(false); });
  }

  function answerFrom(button) {
    var kind = button.dataset.kind;
    var answer = { kind: kind };
    if (kind === "preference") { answer.winner = Number(button.dataset.winner); }
    if (kind === "coactive") {
      answer.parameter = button.dataset.parameter;
      answer.direction = button.dataset.direction;
      answer.size = button.dataset.size;
    }
    return answer;
  }

  function answer(button) {
    var p = panel();
    var sid = p.dataset.session, trial = Number(p.dataset.trial);
    var token = tokenFor(trial);
    run(function () {
      return post("/api/sessions/" + sid + "/answers",
                  { trial: trial, answer: answerFrom(button), token: token });
    }, function (data, err) {
      // A refused answer or a recorded one frees the token; a lost connection keeps it,
      // so that trying again cannot record the answer twice.
      if (data || err instanceof HttpError) { delete tokens[trial]; }
    });
  }

  function history(action, event) {
    // The history version refuses a repeated click once the first one went through.
    var p = panel();
    var body = { version: p.dataset.version, token: newToken() };
    if (action === "restore") { body.event = Number(event); }
    run(function () {
      return post("/api/sessions/" + p.dataset.session + "/" + action, body);
    }, function () {});
  }

  document.addEventListener("click", function (ev) {
    var button = ev.target.closest("#panel button");
    if (!button || button.disabled) { return; }
    if (button.dataset.kind) { answer(button); }
    else if (button.dataset.action) { history(button.dataset.action, button.dataset.event); }
  });

  document.addEventListener("keydown", function (ev) {
    if (ev.ctrlKey || ev.metaKey || ev.altKey || /INPUT|SELECT|TEXTAREA/.test(ev.target.tagName)) {
      return;
    }
    var button = panel().querySelector('button[data-key="' + ev.key.toLowerCase() + '"]');
    if (button && !button.disabled) { ev.preventDefault(); button.click(); }
  });

  var select = document.getElementById("session-select");
  if (select) {
    select.addEventListener("change", function () {
      window.location.assign("/sessions/" + select.value);
    });
  }
})();
