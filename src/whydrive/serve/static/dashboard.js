// The dashboard page: polls frames (long poll on /api/frame.jpg?after=id), state, minimap and
// the forensic log; posts questions. No framework, so the page works offline from the car.
"use strict";
const $ = (id) => document.getElementById(id);
let frameId = -1, frames = 0, stamps = [], logSince = null, lastSeq = 0, replayReady = false;
let boxTimer = null;

// Place a box given in frame pixels (the model's frame: rec.frame) over an image shown at
// another size.
function placeBox(el, img, box, label, frameW = 640, frameH = 480) {
  const sx = img.clientWidth / frameW, sy = img.clientHeight / frameH;
  el.style.left = `${box[0] * sx}px`; el.style.top = `${box[1] * sy}px`;
  el.style.width = `${Math.max(2, (box[2] - box[0]) * sx)}px`;
  el.style.height = `${Math.max(2, (box[3] - box[1]) * sy)}px`;
  el.querySelector("span").textContent = label;
  el.hidden = false;
}

function boxLabel(rec) {
  const what = rec.cause || rec.family || "evidence";
  return rec.actor_id != null && rec.actor_id >= 0 ? `${what} (actor ${rec.actor_id})` : what;
}

// The live view shows the box of the newest answer about an object for a few seconds.
function flashBox(rec) {
  if (!rec.box) return;
  placeBox($("camera-box"), $("camera"), rec.box, boxLabel(rec));
  clearTimeout(boxTimer);
  boxTimer = setTimeout(() => { $("camera-box").hidden = true; }, 2500);
}

async function frameLoop() {
  for (;;) {
    try {
      const r = await fetch(`/api/frame.jpg?after=${frameId}`, {cache: "no-store"});
      if (r.ok) {
        frameId = parseInt(r.headers.get("X-Frame-Id") || "-1", 10);
        const url = URL.createObjectURL(await r.blob());
        const img = $("camera"), old = img.src;
        img.src = url;
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
        frames += 1;
        const now = performance.now();
        stamps.push(now);
        while (stamps.length && now - stamps[0] > 1000) stamps.shift();
        $("frames").textContent = frames;
        $("fps").textContent = stamps.length;
      } else {
        await new Promise((ok) => setTimeout(ok, 200));
      }
    } catch (e) {
      $("status").textContent = "connection lost, retrying";
      await new Promise((ok) => setTimeout(ok, 500));
    }
  }
}

async function stateLoop() {
  try {
    const s = await (await fetch("/api/state")).json();
    $("status").textContent = s.error ? `drive stopped: ${s.error}` :
      (s.paused ? "paused" : "driving");
    $("pause").textContent = s.paused ? "Resume" : "Pause";
    if (s.speed_mps != null) {
      $("speed").textContent = (s.speed_mps * 3.6).toFixed(0);
      $("steering").textContent = s.steering.toFixed(2);
      $("action").textContent = s.action;
    }
    // Suggested questions follow the scene (a light ahead, stopping, someone crossing).
    const want = JSON.stringify(s.suggested);
    if ($("suggested").dataset.qs !== want) {
      $("suggested").dataset.qs = want;
      $("suggested").innerHTML = "";
      for (const q of s.suggested) {
        const b = document.createElement("button");
        b.type = "button"; b.textContent = q; b.className = "suggest";
        b.onclick = () => ask(q);
        $("suggested").appendChild(b);
      }
    }
    if (s.replay && !replayReady) { replayReady = true; setupReplay(); }
    // The agent's safety shield overrode the actor's command on this step: say so, since
    // the braking is then the shield's and not the learned policy's.
    const shield = s.shield ? ` (safety shield braking for ${s.shield.replace("_", " ")})` : "";
    if (s.longitudinal_action) {
      $("action").textContent = `${s.longitudinal_action}, ${s.action}${shield}`;
    }
  } catch (e) { /* the frame loop reports the connection */ }
  setTimeout(stateLoop, 250);
}

function minimapLoop() {
  $("minimap").src = `/api/minimap.png?t=${Date.now()}`;
  setTimeout(minimapLoop, 500);
}

function showAnswer(rec, box) {
  box.querySelector("#answer-text, .answer-text").textContent = rec.answer;
  const act = box.querySelector("#answer-action, .answer-action");
  act.textContent = rec.action;
  const ag = box.querySelector("#agree, .agreement");
  if (rec.agree === null || rec.agree === undefined) {
    ag.textContent = ""; ag.className = "";
  } else if (rec.cause && rec.logged_cause) {
    ag.textContent = rec.agree ? `agrees (cause: ${rec.logged_cause})` :
      `DISAGREES (the drive found: ${rec.logged_cause})`;
    ag.className = rec.agree ? "agree" : "disagree";
  } else {
    ag.textContent = rec.agree ? "agrees" : `DISAGREES (answer says ${rec.answer_action || "nothing"})`;
    ag.className = rec.agree ? "agree" : "disagree";
  }
  const ev = box.querySelector("#evidence");
  if (ev) {
    ev.hidden = !rec.box;
    if (rec.box) {
      const img = $("evidence-frame");
      $("evidence-text").textContent = `Where: ${boxLabel(rec)}, on frame ${rec.frame.id}`;
      img.onload = () => placeBox($("evidence-box"), img, rec.box, boxLabel(rec));
      img.src = `/api/frames/${rec.frame.file}`;
      flashBox(rec);
    }
  }
  const unk = box.querySelector("#unknown");
  if (unk) unk.textContent = rec.unknown_words.length ?
    `Words the model does not know: ${rec.unknown_words.join(", ")}` : "";
  const bars = box.querySelector("#bars, .bars");
  bars.innerHTML = "";
  for (const t of rec.top5) {
    const row = document.createElement("div");
    row.className = "bar";
    row.innerHTML = `<span class="label"></span><span class="fill"></span><span class="p"></span>`;
    row.querySelector(".label").textContent = t.answer;
    row.querySelector(".fill").style.width = `${Math.max(1, t.p * 200)}px`;
    row.querySelector(".p").textContent = `${(t.p * 100).toFixed(1)}%`;
    bars.appendChild(row);
  }
  box.hidden = false;
}

async function ask(q) {
  const r = await fetch("/api/ask", {method: "POST", headers: {"Content-Type": "application/json"},
                                     body: JSON.stringify({question: q})});
  const rec = await r.json();
  if (!r.ok) { $("status").textContent = `question refused: ${JSON.stringify(rec.detail)}`; return; }
  showAnswer(rec, $("answer"));
  logLoop(true);
}

async function logLoop(once) {
  try {
    const q = logSince === null ? "" : `?from=${logSince}`;
    const recs = await (await fetch(`/api/log${q}`)).json();
    for (const r of recs) {
      if (r.seq <= lastSeq) continue;
      lastSeq = r.seq;
      logSince = r.t_s;
      const tr = document.createElement("tr");
      tr.className = r.agree === false ? "bad" : "";
      tr.dataset.seq = r.seq;
      if (r.kind === "auto" && once !== true) flashBox(r);
      const about = [r.family, r.cause, r.actor_id >= 0 ? `actor ${r.actor_id}` : null]
        .filter((x) => x).join(", ");
      const action = (r.longitudinal_action ? `${r.longitudinal_action}, ${r.action}` : r.action)
        + (r.shield ? ` [shield: ${r.shield}]` : "");
      for (const v of [r.seq, r.time.slice(11, 23), r.kind, action, r.question, r.answer,
                       about, r.top5[0].p.toFixed(2),
                       r.agree === null || r.agree === undefined ? "–" : (r.agree ? "yes" : "NO")]) {
        const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
      }
      $("log").prepend(tr);
      while ($("log").childElementCount > 200) $("log").lastChild.remove();
    }
  } catch (e) { /* retried */ }
  if (!once) setTimeout(() => logLoop(false), 1000);
}

let timeline = [];
async function setupReplay() {
  $("replay").hidden = false;
  const eps = await (await fetch("/api/replay/episodes")).json();
  for (const e of eps) {
    const o = document.createElement("option");
    o.value = e.episode; o.textContent = `episode ${e.episode} (${e.outcome})`;
    $("episode").appendChild(o);
  }
  $("episode").onchange = loadEpisode;
  $("timeline").oninput = scrub;
  $("replay-ask").onclick = async () => {
    const ep = $("episode").value, i = $("timeline").value;
    const r = await fetch(`/api/replay/${ep}/${i}/ask`, {method: "POST",
      headers: {"Content-Type": "application/json"},
      body: JSON.stringify({question: "Why is the car doing this?"})});
    if (r.ok) { replayLog.push(await r.json()); scrub(); }
  };
  if (eps.length) loadEpisode();
}

let replayLog = [];
async function loadEpisode() {
  const ep = $("episode").value;
  timeline = await (await fetch(`/api/replay/${ep}/timeline`)).json();
  $("timeline").max = Math.max(0, timeline.length - 1);
  const all = await (await fetch(`/api/log?limit=10000`)).json();
  replayLog = all.filter((r) => r.source === "replay" && String(r.episode) === ep);
  scrub();
}

function scrub() {
  const ep = $("episode").value, i = parseInt($("timeline").value, 10), row = timeline[i];
  if (!row) return;
  $("replay-frame").src = `/api/replay/${ep}/${i}.jpg`;
  $("replay-t").textContent = `t = ${row.t_s.toFixed(1)} s`;
  $("replay-action").textContent = row.maneuver;
  const box = $("replay-triplets");
  box.innerHTML = "";
  // The triplets asked within a second of this moment of the recording.
  for (const r of replayLog.filter((r) => Math.abs(r.sim_t_s - row.t_s) <= 1.0)) {
    const p = document.createElement("p");
    p.textContent = `${r.action} | ${r.question} | ${r.answer} (${(r.top5[0].p * 100).toFixed(0)}%)`
      + (r.agree ? "" : " — DISAGREES");
    box.appendChild(p);
  }
}

$("ask").onsubmit = (ev) => { ev.preventDefault(); ask($("question").value); };
$("pause").onclick = async () => {
  const paused = $("pause").textContent === "Pause";
  await fetch(paused ? "/api/pause" : "/api/resume", {method: "POST"});
};
frameLoop(); stateLoop(); minimapLoop(); logLoop(false);
