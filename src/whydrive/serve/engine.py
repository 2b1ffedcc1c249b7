"""The dashboard's back end without the web: the live drive, the question answerer and the log.

Why the pieces are shaped as they are (2 CPU cores, no GPU):

- The image encoder (EfficientNet-Lite2) takes hundreds of milliseconds per frame on these
  cores, the answer head a few. So frames are encoded by their own thread, at most once per
  `encode_interval_s` (and at once for each automatic explanation), and questions are answered
  against the newest encoded frame. A question's latency is then the head's, not the
  encoder's, and the log records which frame (id, time, SHA-256 of its JPEG) the answer was
  actually computed on, so an investigator never mistakes it for the frame of the question's
  instant.
- All questions go through one answer thread that takes every pending question as one batch:
  model calls are serialized (no oversubscription of 2 cores) and batched under load, and the
  event loop only awaits futures.
- Each answer is committed to the forensic log before its reply is released, so every answer
  a passenger saw is in the log.
"""

from __future__ import annotations

import hashlib
import io
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from whydrive.dataset.protocols import maneuver_of_answer
from whydrive.serve.forensic import ForensicLog
from whydrive.serve.questions import (
    MANEUVER_AUTO,
    MANEUVER_SUGGESTED,
    auto_question,
    scene_fields,
    suggestions,
)
from whydrive.vqa.explainer import Explainer

AUTO_QUESTION = MANEUVER_AUTO
SUGGESTED_QUESTIONS = MANEUVER_SUGGESTED
MAX_BATCH = 64


def jpeg(frame: np.ndarray, quality: int = 80) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass
class Snapshot:
    """One rendered moment: the frame, its JPEG and the car's state then."""

    frame_id: int
    frame: np.ndarray
    jpeg: bytes
    info: dict[str, Any]
    source: str = "live"
    episode: int = 0
    sha256: str = ""

    def __post_init__(self) -> None:
        if not self.sha256:
            self.sha256 = hashlib.sha256(self.jpeg).hexdigest()

    def state(self) -> dict[str, Any]:
        """The JSON-able part a record or the page needs."""
        i = self.info
        return {"source": self.source, "episode": self.episode,
                "sim_t_s": _finite(float(i.get("t_s", 0.0))),
                "pose": {"x": _finite(float(i["x"])), "y": _finite(float(i["y"])),
                         "yaw": _finite(float(i["yaw"]))},
                "speed_mps": _finite(float(i["speed_mps"])),
                "steering": _finite(float(i["steering"])),
                "throttle": _finite(float(i["throttle"])),
                "action": str(i["maneuver"]),
                **({"longitudinal_action": str(i["longitudinal_action"])}
                   if "longitudinal_action" in i else {}),
                # The hazard the agent's safety shield braked for on this step, where it did:
                # the command logged is then the shield's, not the actor's.
                **({"shield": str(i["shield"])} if i.get("shield") else {})}

    def frame_ref(self) -> dict[str, Any]:
        return {"id": self.frame_id, "source": self.source, "episode": self.episode,
                "sim_t_s": _finite(float(self.info.get("t_s", 0.0))), "sha256": self.sha256,
                "file": f"{self.sha256}.jpg"}


@dataclass
class Encoded:
    """A snapshot with its image features, ready for the answer head."""

    snap: Snapshot
    pooled: torch.Tensor
    grid: torch.Tensor
    prev_grid: torch.Tensor | None


@dataclass
class _Job:
    question: str
    kind: str
    at: Snapshot | None  # the car's state at question time (None: use the encoded frame's)
    features: Encoded | None = None  # None: the newest encoded frame
    future: Future = field(default_factory=Future)


class Answerer:
    """Encodes frames and answers questions on them, logging every answer."""

    def __init__(self, explainer: Explainer, log: ForensicLog, frames_dir: str | Path,
                 encode_interval_s: float = 1.0) -> None:
        self.ex = explainer
        self.log = log
        self.frames_dir = Path(frames_dir)
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.encode_interval_s = encode_interval_s
        self.latest: Encoded | None = None
        self._ready = threading.Event()
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._enc_lock = threading.Lock()
        self._enc_wake = threading.Event()
        self._enc_pending: tuple[Snapshot, Snapshot | None] | None = None
        self._auto: deque[tuple[Snapshot, Snapshot | None]] = deque(maxlen=8)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._answer_loop, name="vqa-answer",
                                          daemon=True),
                         threading.Thread(target=self._encode_loop, name="vqa-encode",
                                          daemon=True)]
        self.need_prev = explainer.config.reads_prev_frame
        self.scene = explainer.protocol == "scene"
        self.stats = {"batches": 0, "answers": 0, "head_s": 0.0, "log_s": 0.0, "encodes": 0,
                      "encode_s": 0.0}
        """Running totals, shown by /api/state, to see where an answer's time goes."""

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        self._enc_wake.set()
        self._jobs.put(None)
        for t in self._threads:
            t.join(timeout=10)

    # ---- encoding ---------------------------------------------------------------------

    def offer(self, snap: Snapshot, prev: Snapshot | None) -> None:
        """The newest frame (and the one about 0.1 s before it); encoded when the
        encode thread is next due."""
        with self._enc_lock:
            self._enc_pending = (snap, prev)
        if self.latest is None:
            self._enc_wake.set()

    def explain_now(self, snap: Snapshot, prev: Snapshot | None) -> None:
        """Encode this frame at once and log an automatic explanation of it."""
        with self._enc_lock:
            self._auto.append((snap, prev))
        self._enc_wake.set()

    def encode(self, snap: Snapshot, prev: Snapshot | None) -> Encoded:
        frames = [snap.frame] + ([(prev or snap).frame] if self.need_prev else [])
        t0 = time.perf_counter()
        with torch.no_grad():
            pooled, grid = self.ex.encoder.encode(frames)
        self.stats["encodes"] += 1
        self.stats["encode_s"] += time.perf_counter() - t0
        path = self.frames_dir / f"{snap.sha256}.jpg"
        if not path.exists():  # the frame reference of every record resolves to a file
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(snap.jpeg)
            tmp.replace(path)
        return Encoded(snap, pooled[:1], grid[:1], grid[1:2] if self.need_prev else None)

    def _encode_loop(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            self._enc_wake.wait(timeout=0.05)
            self._enc_wake.clear()
            with self._enc_lock:
                auto = self._auto.popleft() if self._auto else None
                due = time.monotonic() - last >= self.encode_interval_s or self.latest is None
                pending = self._enc_pending if (auto is None and due) else None
                if pending is not None:
                    self._enc_pending = None
            if auto is not None:
                enc = self.encode(*auto)
                self.latest = enc
                self._ready.set()
                last = time.monotonic()
                self.submit(auto_question(self.scene, enc.snap.info), "auto", at=enc.snap,
                            features=enc)
                self._enc_wake.set()  # more automatic ones may be queued
            elif pending is not None:
                self.latest = self.encode(*pending)
                self._ready.set()
                last = time.monotonic()

    def wait_ready(self, timeout: float) -> bool:
        return self._ready.wait(timeout)

    # ---- answering ----------------------------------------------------------------------

    def submit(self, question: str, kind: str = "question", at: Snapshot | None = None,
               features: Encoded | None = None) -> Future:
        """Queue a question; the future gives the logged record."""
        job = _Job(question, kind, at, features)
        self._jobs.put(job)
        return job.future

    def probabilities(self, feats: list[Encoded], questions: list[str]) -> np.ndarray:
        """Explainer.probabilities from precomputed features."""
        return self.answers(feats, questions)[0]

    def answers(self, feats: list[Encoded], questions: list[str]):
        """(probabilities, evidence or None) from precomputed features."""
        return self.ex.answer_features(
            torch.cat([f.pooled for f in feats]), torch.cat([f.grid for f in feats]),
            torch.cat([f.prev_grid for f in feats]) if self.need_prev else None, questions)

    def suggestions(self, info: dict[str, Any] | None) -> list[str]:
        return suggestions(self.scene, info)

    def _answer_loop(self) -> None:
        if self.ex.sentences is not None:  # load MiniLM now, not on the first passenger's time
            self.ex.sentences(list(self.suggestions(None)))
        while True:
            job = self._jobs.get()
            if job is None:
                return
            jobs = [job]
            while len(jobs) < MAX_BATCH:
                try:
                    nxt = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    self._jobs.put(None)
                    break
                jobs.append(nxt)
            try:
                if self.latest is None and not self._ready.wait(60):
                    raise RuntimeError("no frame has been encoded yet")
                feats = [j.features or self.latest for j in jobs]
                # Identical (frame, question) pairs get identical answers: compute each once
                # (under load most passengers ask the suggested questions of the same frame).
                keys = [(id(f), j.question) for f, j in zip(feats, jobs, strict=True)]
                uniq = list(dict.fromkeys(keys))
                first = {k: i for i, k in reversed(list(enumerate(keys)))}
                t0 = time.perf_counter()
                p_uniq, ev_uniq = self.answers([feats[first[k]] for k in uniq],
                                               [k[1] for k in uniq])
                row = {k: i for i, k in enumerate(uniq)}
                probs = [p_uniq[row[k]] for k in keys]
                evidence = [ev_uniq[row[k]] if ev_uniq is not None else None for k in keys]
                t1 = time.perf_counter()
            except Exception as e:  # every waiting client gets the error, the loop lives on
                for j in jobs:
                    j.future.set_exception(e)
                continue
            try:
                recs = self.log.append_many([self._record(j, f, p, e) for j, f, p, e in
                                             zip(jobs, feats, probs, evidence, strict=True)])
            except Exception as e:
                for j in jobs:
                    j.future.set_exception(e)
                continue
            for j, rec in zip(jobs, recs, strict=True):
                j.future.set_result(rec)
            st = self.stats
            st["batches"] += 1
            st["answers"] += len(jobs)
            st["head_s"] += t1 - t0
            st["log_s"] += time.perf_counter() - t1

    def _record(self, job: _Job, feat: Encoded, p: np.ndarray, evidence=None
                ) -> dict[str, Any]:
        top = np.argsort(-p)[:5]
        top5 = [{"answer": self.ex.answers[i], "p": round(float(p[i]), 6)} for i in top]
        at = job.at or feat.snap
        state = at.state()
        named = maneuver_of_answer(top5[0]["answer"])
        agree: bool | None = named is not None and named.value == state["action"]
        rec = {"t_s": round(time.time(), 6),
               "time": datetime.now(UTC).isoformat(timespec="milliseconds"),
               "kind": job.kind, **state, "question": job.question,
               "unknown_words": self.ex.unknown_words(job.question),
               "answer": top5[0]["answer"], "top5": top5,
               "answer_action": named.value if named else None}
        if self.scene:
            # Family, cause, box and actor of the answer; the box is of the frame the answer
            # was computed on (`frame`), whose actors are the ones it may name.
            sc = scene_fields(job.question, top5[0]["answer"], evidence, feat.snap.info)
            rec.update(sc)
            if sc["cause"] is not None and at.info.get("cause") is not None:
                agree = sc["cause"] == at.info["cause"]
            elif named is None:
                agree = None  # the answer names neither a maneuver nor a cause
        rec.update(agree=agree, checkpoint=self.ex.checkpoint_hash,
                   frame=feat.snap.frame_ref())
        return rec


class LiveDrive(threading.Thread):
    """Steps env + driver at 30 Hz real time and renders camera frames, in one thread (the
    camera's GL context must be made and used in the same thread)."""

    def __init__(self, town: str, make_driver: Callable, on_frame: Callable[[Snapshot,
                 Snapshot | None], None], on_maneuver: Callable[[Snapshot, Snapshot | None],
                                                                None],
                 width: int = 640, height: int = 480, render_every: int = 2,
                 appearance: str = "noon", seed: int = 0, prev_offset_s: float = 0.1,
                 traffic: str = "none", far_signals: bool = False) -> None:
        """`on_maneuver` is called on each change of the maneuver and, in traffic, of the
        longitudinal action (stopping, waiting, moving off, ...). `far_signals`: each light
        also has a head across its junction (`TrafficConfig.far_signals`), as in drives
        recorded with `--far-signals`."""
        from whydrive.world.traffic.config import traffic_of

        super().__init__(name="live-drive", daemon=True)
        self.traffic = traffic
        self.env_traffic = traffic_of(traffic, far_signals)  # refuses far heads without lights
        self.town, self.make_driver = town, make_driver
        self.on_frame, self.on_maneuver = on_frame, on_maneuver
        self.width, self.height, self.render_every = width, height, render_every
        self.appearance, self.seed, self.prev_offset_s = appearance, seed, prev_offset_s
        self.paused = threading.Event()
        self.stopped = threading.Event()
        self.latest: Snapshot | None = None
        self.route = None
        self.frames_rendered = 0
        self.error: str | None = None
        self.cond = threading.Condition()
        # (sim step, snapshot) of the last frames: the previous frame handed on with each one
        # is the one nearest `prev_offset_s` earlier, as in the datasets the model learnt on.
        self._recent: deque[tuple[int, Snapshot]] = deque(maxlen=8)

    def run(self) -> None:
        try:
            self._run()
        except Exception as e:  # shown on the page and in /api/state
            self.error = f"{type(e).__name__}: {e}"
            raise

    def _run(self) -> None:
        from whydrive.agent.causes import LongitudinalLabeller, probe_for
        from whydrive.config import EnvConfig
        from whydrive.env.town_env import TownDriveEnv
        from whydrive.sensors.camera import Camera

        env = TownDriveEnv(self.town, EnvConfig(traffic=self.env_traffic))
        policy, reset = self.make_driver(env.config)
        probe = probe_for(policy)
        owner = getattr(policy, "__self__", None)  # an AgentDriver tells what its shield did
        labeller = LongitudinalLabeller(env.config.dt_s * env.config.action_repeat)
        cam = Camera(env.town, self.width, self.height, appearance=self.appearance)
        dt = env.config.dt_s * env.config.action_repeat
        episode, frame_id = 0, 0
        try:
            while not self.stopped.is_set():
                obs, info = env.reset(seed=self.seed * 1_000_003 + episode)
                reset()
                self.route = env.route
                self._recent.clear()
                labeller.reset()
                maneuver, longitudinal, step, done = None, None, 0, False
                next_t = time.monotonic()
                while not done and not self.stopped.is_set():
                    if self.paused.is_set():
                        time.sleep(0.05)
                        next_t = time.monotonic()
                        continue
                    obs, _, term, trunc, info = env.step(policy(obs))
                    if getattr(owner, "last_shield", None):
                        info = {**info, "shield": owner.last_shield}
                    done = term or trunc
                    lon = labeller.update(info["speed_mps"]) if env.traffic is not None \
                        else None
                    changed = info["maneuver"] != maneuver or lon != longitudinal
                    if step % self.render_every == 0 or changed:
                        frame_id += 1
                        info = dict(info)
                        if env.traffic is None:
                            frame = cam.render(info["x"], info["y"], info["yaw"])
                        else:
                            frame = self._traffic_frame(cam, env, info, obs, lon, probe)
                        snap = Snapshot(frame_id, frame, jpeg(frame), info, episode=episode)
                        want = step - self.prev_offset_s / dt
                        prev = min(self._recent, key=lambda r: (abs(r[0] - want), r[0]),
                                   default=(0, None))[1]
                        self._recent.append((step, snap))
                        with self.cond:
                            self.latest = snap
                            self.frames_rendered += 1
                            self.cond.notify_all()
                        if changed:
                            maneuver, longitudinal = info["maneuver"], lon
                            self.on_maneuver(snap, prev)
                        else:
                            self.on_frame(snap, prev)
                    step += 1
                    next_t += dt
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -1.0:  # far behind (machine busy): drop the debt
                        next_t = time.monotonic()
                episode += 1
        finally:
            cam.close()
            env.close()

    @staticmethod
    def _traffic_frame(cam, env, info: dict, obs, longitudinal: str, probe) -> np.ndarray:
        """Render with the traffic; adds to `info` the longitudinal action, its cause (by
        intervention on the driver, as a recorded drive logs it) and the actors in view
        with their boxes (what a scene answer's box is matched against)."""
        from whydrive.dataset.scene import VISIBLE_MIN, VISIBLE_PX_MIN
        from whydrive.drivelog.rows import frame_causes, light_row

        tr = env.traffic
        cap = cam.capture(info["x"], info["y"], info["yaw"], tr.actors(), tr.lights(),
                          tr.crossings)
        info.update(frame_causes(probe, obs, info, longitudinal, env.config))
        # The ego's light's head as the frame shows it (whether its colour can be asked).
        size = (cam.width, cam.height)
        info.update(light_row(cap.lights, int(info["light_id"]), size, size))
        a, b = info["actors"], cap.actors
        seen = np.flatnonzero(b.in_view & np.asarray(a["active"]) & (b.visible >= VISIBLE_MIN)
                              & (b.visible_px >= VISIBLE_PX_MIN))
        info["visible_actors"] = [{"id": int(a["id"][i]), "kind": str(a["kind"][i]),
                                   "box": [float(v) for v in b.box[i]]} for i in seen]
        info.pop("actors", None)  # arrays of every actor: not for the snapshot
        return cap.image
