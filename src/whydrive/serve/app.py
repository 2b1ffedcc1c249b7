"""The passenger dashboard: FastAPI on uvicorn, one page, a JSON API and the forensic log.

PAPER.md s.5: a passenger asks the car about its action and gets an answer, and every
action-question-answer triplet is kept for accident investigation. The heavy work runs in
threads (engine.py) so the event loop only moves bytes and awaits futures.

Unknown words: the answer is given anyway and the words are reported in `unknown_words`
(and logged), because a passenger's question deserves an answer and the strong model's
sentence encoder handles any word; the paper model maps them to <unk>, which the field makes
visible.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import re
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from PIL import Image
from pydantic import BaseModel, Field, field_validator

from whydrive.drivelog.frames import FrameReader, parse_ref
from whydrive.serve.engine import Answerer, LiveDrive, Snapshot, jpeg
from whydrive.serve.forensic import DEFAULT_CHECKPOINT_EVERY, ForensicLog
from whydrive.serve.signing import Signer, default_key_path, load_or_create_key, pub_path

STATIC = Path(__file__).parent / "static"
MAX_BODY_BYTES = 16 * 1024
MAX_QUESTION_CHARS = 300


class AskRequest(BaseModel):
    question: str = Field(..., max_length=MAX_QUESTION_CHARS,
                          description="Free text, e.g. 'Why is the car doing this?'")

    @field_validator("question")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        v = " ".join(v.split())
        if not v:
            raise ValueError("question is empty")
        return v


class TopAnswer(BaseModel):
    answer: str
    p: float


class AskResponse(BaseModel):
    answer: str
    top5: list[TopAnswer]
    action: str = Field(description="the maneuver the car was performing when asked")
    agree: bool | None = Field(description="the top answer names the maneuver the car "
                               "performs (a scene model's cause answer: the cause the drive "
                               "found); null when the answer names neither")
    family: str | None = Field(None, description="scene models: the question's family")
    cause: str | None = Field(None, description="scene models: the cause the answer names")
    box: list[float] | None = Field(None, description="scene models: x0, y0, x1, y1 (frame "
                                    "pixels) of the object the answer is about")
    actor_id: int | None = Field(None, description="scene models: the actor in view that "
                                 "box is (-1: none)")
    longitudinal_action: str | None = None
    logged_cause: str | None = None
    answer_action: str | None
    unknown_words: list[str]
    seq: int = Field(description="the forensic record of this answer")
    frame: dict[str, Any]


class BodyLimit:
    """Refuses request bodies over `limit` bytes with 413 before they are read whole, whether
    or not Content-Length is given (so a 10 MB upload cannot tie up memory)."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > self.limit:
                return await _too_large(send, self.limit)
        seen = 0

        async def limited() -> dict:
            nonlocal seen
            msg = await receive()
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                raise _TooLarge
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await _too_large(send, self.limit)


class _TooLarge(Exception):
    pass


async def _too_large(send: Any, limit: int) -> None:
    body = json.dumps({"detail": f"request body over {limit} bytes"}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def _make_driver(agent_dir: str | Path):
    """`make(env_config) -> (policy, reset)`: the trained agent, or 'expert' for the scripted
    pure-pursuit driver (useful when no agent is trained)."""
    if str(agent_dir) == "expert":
        from whydrive.agent.expert import expert_policy

        return expert_policy
    from whydrive.agent.policy import load_agent_policy

    return load_agent_policy(agent_dir)


class Replay:
    """A recorded drive (DriveLog) served frame by frame for the timeline."""

    def __init__(self, drive_dir: str | Path) -> None:
        from whydrive.drivelog import DriveLog

        self.log = DriveLog(drive_dir)
        self._tables: dict[int, Any] = {}
        self._reader = FrameReader(videos=2)
        self._lock = threading.Lock()

    def table(self, episode: int):
        if episode not in self._tables:
            self._tables[episode] = self.log.table(episode)
        return self._tables[episode]

    def snapshot(self, episode: int, index: int) -> Snapshot:
        t = self.table(episode)
        if not 0 <= index < len(t):
            raise IndexError(index)
        row = t.iloc[index].to_dict()
        ref = self.log.frame_ref(row["image"])
        if parse_ref(ref) is None:  # a JPEG frame: served and logged as recorded
            data = Path(ref).read_bytes()
            frame = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        else:  # a frame of the episode's video, decoded (forward, as the timeline plays)
            with self._lock:
                frame = np.array(self._reader.read(ref))
            data = jpeg(frame, quality=90)
        return Snapshot(index, frame, data, row, source="replay", episode=episode)


def create_app(agent_dir: str | Path, model_dir: str | Path, town: str, db_path: str | Path,
               drive_dir: str | Path | None = None, *, width: int = 640, height: int = 480,
               encode_interval_s: float = 1.0, appearance: str = "noon",
               seed: int = 0, torch_threads: int | None = 1,
               key_path: str | Path | None = None,
               checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
               witness_out: str | Path | None = None, traffic: str = "none",
               far_signals: bool | None = None) -> FastAPI:
    """The dashboard app. Threads start with the app's lifespan (uvicorn or `with
    TestClient(app)`) and stop with it. `torch_threads`: torch's intra-op threads while the
    app runs; 1 by default because the encoder, the answer head and the renderer already
    run in parallel threads, and on 2 shared cores a 2-thread head took 4x longer (41 ms vs
    10 ms for one question) from oversubscription.

    The log is signed (signing.py) with the key in `key_path` (default: `default_key_path()`),
    made when the app starts if there is none: a checkpoint every `checkpoint_every` records
    and one when the app stops; with `witness_out`, each checkpoint's signed head is also
    appended to that file. `far_signals` (far-side light heads in the live drive): by
    default as in the drives the explainer learnt from, in traffic."""
    from whydrive.vqa.explainer import Explainer

    explainer = Explainer(model_dir)
    if far_signals is None:
        far_signals = explainer.far_signals and traffic != "none"
    make_driver = _make_driver(agent_dir)
    replay = Replay(drive_dir) if drive_dir is not None else None
    db_path = Path(db_path)
    frames_dir = db_path.with_name(db_path.name + ".frames")
    key_file = Path(key_path) if key_path is not None else default_key_path()
    state: dict[str, Any] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        threads_before = torch.get_num_threads()
        if torch_threads is not None:
            torch.set_num_threads(torch_threads)
        key, made = load_or_create_key(key_file)
        signer = Signer(key, key_file)
        log = ForensicLog(db_path, signer=signer, checkpoint_every=checkpoint_every,
                          witness=witness_out)
        say = logging.getLogger("uvicorn.error").info
        if made:
            say("made the forensic signing key %s (mode 0600); keep a copy of its public key "
                "(`whydrive log key`) where whoever will verify the log can trust it",
                key_file)
        say("forensic log %s: signed by key %s (public key in %s), a checkpoint every %d "
            "records%s", db_path, signer.fingerprint, pub_path(db_path), checkpoint_every,
            f", witnessed in {witness_out}" if witness_out is not None else "")
        ans = Answerer(explainer, log, frames_dir, encode_interval_s)
        live = LiveDrive(town, make_driver, ans.offer, ans.explain_now, width, height,
                         appearance=appearance, seed=seed,
                         prev_offset_s=explainer.prev_offset_s, traffic=traffic,
                         far_signals=far_signals)
        state.update(log=log, ans=ans, live=live)
        ans.start()
        live.start()
        try:
            yield
        finally:
            live.stopped.set()
            live.join(timeout=10)
            ans.stop()
            log.close()  # the shutdown checkpoint: a clean stop leaves nothing unsigned
            torch.set_num_threads(threads_before)

    app = FastAPI(title="whydrive dashboard", lifespan=lifespan,
                  description="Ask the car why; every answer goes to a hash-chained log.")
    app.add_middleware(BodyLimit, limit=MAX_BODY_BYTES)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Non-UTF-8 bytes and broken JSON land here too; say what was wrong, briefly.
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    def live() -> LiveDrive:
        return state["live"]

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    @app.get("/api/state")
    async def api_state() -> dict[str, Any]:
        """The car now: frame id, action, speed, steering, paused, frames rendered."""
        lv = live()
        snap = lv.latest
        out: dict[str, Any] = {"paused": lv.paused.is_set(), "frames": lv.frames_rendered,
                               "error": lv.error,
                               "suggested": state["ans"].suggestions(
                                   snap.info if snap is not None else None),
                               "traffic": traffic, "far_signals": far_signals,
                               "checkpoint": explainer.checkpoint_hash,
                               "replay": replay is not None,
                               "answerer": dict(state["ans"].stats)}
        if snap is not None:
            out.update(frame_id=snap.frame_id, **snap.state())
        return out

    @app.get("/api/frame.jpg", responses={200: {"content": {"image/jpeg": {}}}})
    async def frame(after: int = -1) -> Response:
        """The newest frame; with `after`, waits (up to 1 s) for a frame newer than that id,
        so a page polling in a loop gets every frame once without spinning."""
        lv = live()
        deadline = time.monotonic() + 1.0
        while (lv.latest is None or lv.latest.frame_id <= after) and \
                time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        snap = lv.latest
        if snap is None:
            raise HTTPException(503, "no frame yet")
        return Response(snap.jpeg, media_type="image/jpeg",
                        headers={"X-Frame-Id": str(snap.frame_id), "Cache-Control": "no-store"})

    @app.get("/api/frames/{name}", responses={200: {"content": {"image/jpeg": {}}}})
    async def logged_frame(name: str) -> FileResponse:
        """A frame an answer was computed on, by the `file` of its record's frame reference
        (its SHA-256 and .jpg): where the answer's box is drawn."""
        if not re.fullmatch(r"[0-9a-f]{64}\.jpg", name) or not (frames_dir / name).is_file():
            raise HTTPException(404, "no such logged frame")
        return FileResponse(frames_dir / name, media_type="image/jpeg")

    @app.get("/api/stream.mjpg")
    async def stream() -> StreamingResponse:
        """The live view as multipart MJPEG (for an <img> tag or a video tool)."""
        lv = live()

        async def gen():
            last = -1
            while not lv.stopped.is_set():
                snap = lv.latest
                if snap is None or snap.frame_id == last:
                    await asyncio.sleep(0.01)
                    continue
                last = snap.frame_id
                yield (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                       + str(len(snap.jpeg)).encode() + b"\r\n\r\n" + snap.jpeg + b"\r\n")

        return StreamingResponse(gen(), media_type="multipart/x-mixed-replace; boundary=frame")

    bev_cache: dict[str, Any] = {}

    @app.get("/api/minimap.png", responses={200: {"content": {"image/png": {}}}})
    async def minimap() -> Response:
        """The bird's-eye map around the car, heading up, route in yellow."""
        lv = live()
        snap = lv.latest
        if snap is None:
            raise HTTPException(503, "no frame yet")

        def render() -> bytes:
            from whydrive.sensors.birdseye import BirdsEyeView

            if "bev" not in bev_cache:
                bev_cache["bev"] = BirdsEyeView(explainer_town())
            img = bev_cache["bev"].render(snap.info["x"], snap.info["y"], snap.info["yaw"],
                                          route=lv.route, out_px=200)
            return jpeg(img, 85)

        data = await asyncio.to_thread(render)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    def explainer_town():
        from whydrive.world.town import Town

        if "town" not in bev_cache:
            bev_cache["town"] = Town.named(town)
        return bev_cache["town"]

    @app.post("/api/pause")
    async def pause() -> dict[str, bool]:
        live().paused.set()
        return {"paused": True}

    @app.post("/api/resume")
    async def resume() -> dict[str, bool]:
        live().paused.clear()
        return {"paused": False}

    @app.post("/api/ask", response_model=AskResponse,
              responses={413: {"description": "body too large"},
                         422: {"description": "empty, too long or undecodable question"}})
    async def ask(req: AskRequest) -> dict[str, Any]:
        """Answer a question about what the car is doing now; the answer is logged first."""
        lv = live()
        rec = await asyncio.wrap_future(state["ans"].submit(req.question, "question",
                                                            at=lv.latest))
        return rec

    @app.get("/api/log")
    async def api_log(t_from: Annotated[float | None, Query(alias="from")] = None,
                      t_to: Annotated[float | None, Query(alias="to")] = None,
                      limit: Annotated[int, Query(ge=1, le=10_000)] = 200
                      ) -> list[dict[str, Any]]:
        """Forensic records with from <= t_s <= to (unix seconds), oldest first, newest
        `limit` of them."""
        return await asyncio.to_thread(state["log"].query, t_from, t_to, limit)

    @app.get("/api/replay/episodes")
    async def replay_episodes() -> list[dict[str, Any]]:
        if replay is None:
            raise HTTPException(404, "no recorded drive (start with drive_dir)")
        return [{"episode": e["episode"], "frames": e.get("frames"),
                 "outcome": e.get("outcome")} for e in replay.log.episodes]

    @app.get("/api/replay/{episode}/timeline")
    async def replay_timeline(episode: int) -> list[dict[str, Any]]:
        """Per frame: t_s, maneuver, speed and steering, for the scrub bar."""
        if replay is None:
            raise HTTPException(404, "no recorded drive")
        try:
            t = await asyncio.to_thread(replay.table, episode)
        except KeyError as e:
            raise HTTPException(404, str(e)) from e
        cols = [c for c in ("t_s", "maneuver", "speed_mps", "steering") if c in t.columns]
        return json.loads(t[cols].to_json(orient="records"))

    @app.get("/api/replay/{episode}/{index}.jpg")
    async def replay_frame(episode: int, index: int) -> Response:
        if replay is None:
            raise HTTPException(404, "no recorded drive")
        try:
            snap = await asyncio.to_thread(replay.snapshot, episode, index)
        except (KeyError, IndexError) as e:
            raise HTTPException(404, f"no frame {index} in episode {episode}") from e
        return Response(snap.jpeg, media_type="image/jpeg")

    @app.post("/api/replay/{episode}/{index}/ask", response_model=AskResponse)
    async def replay_ask(episode: int, index: int, req: AskRequest) -> dict[str, Any]:
        """Ask about a recorded moment; the frame is encoded on demand and the triplet is
        logged with source 'replay'."""
        if replay is None:
            raise HTTPException(404, "no recorded drive")
        ans: Answerer = state["ans"]
        try:
            snap = await asyncio.to_thread(replay.snapshot, episode, index)
        except (KeyError, IndexError) as e:
            raise HTTPException(404, f"no frame {index} in episode {episode}") from e
        from whydrive.dataset.build import prev_offset_frames

        back = prev_offset_frames(replay.log.fps, ans.ex.prev_offset_s)
        prev = None
        if index >= back:
            prev = await asyncio.to_thread(replay.snapshot, episode, index - back)
        feats = await asyncio.to_thread(ans.encode, snap, prev)
        return await asyncio.wrap_future(ans.submit(req.question, "replay", at=snap,
                                                    features=feats))

    return app


def check_port(host: str, port: int) -> None:
    """Refuse, with ValueError in one sentence, a `host`:`port` the server could not listen
    on (out of range, unknown host, in use), so that this is found before seconds of model
    loading rather than by uvicorn afterwards."""
    import socket

    if not 1 <= port <= 65535:
        raise ValueError(f"port is {port}, expected 1 to 65535")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as e:
        raise ValueError(f"host {host!r} cannot be listened on ({e}); expected an address "
                         f"of this machine such as 127.0.0.1") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as sock:
        # As uvicorn binds: SO_REUSEADDR, so a port left in TIME_WAIT is not taken as in use.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(addr)
        except OSError as e:
            raise ValueError(f"port {port} on {host} cannot be listened on ({e.strerror}); "
                             f"is another server running there? choose another port") from None


def check_startup(town: str, host: str, port: int, db: str | Path,
                  key: str | Path | None = None, witness: str | Path | None = None,
                  checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY) -> None:
    """The dashboard's cheap start-up checks: the port, the forensic log (an existing file
    must be one), its signing key (an existing one must be a private key only its owner
    reads, and the key that signed the log; a missing one must be creatable), the witness
    file and the town. The models and the drive are checked as they load. Reads only."""
    from whydrive.serve.forensic import check_log, check_signing
    from whydrive.serve.signing import check_key_place, load_key
    from whydrive.world.town import Town

    check_port(host, port)
    check_log(db, allow_missing=True)
    if checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every is {checkpoint_every}, expected 1 or more "
                         f"records")
    key_file = Path(key) if key is not None else default_key_path()
    check_key_place(key_file)
    public = load_key(key_file).public_key() if key_file.exists() else None
    check_signing(db, public, key_path=key_file, witness=witness)
    Town.named(town)


def serve(agent: str | Path, model: str | Path, town: str, host: str = "127.0.0.1",
          port: int = 8000, db: str | Path = "forensic.db",
          drive: str | Path | None = None, key: str | Path | None = None,
          checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
          witness: str | Path | None = None, traffic: str = "none",
          far_signals: bool | None = None) -> None:
    """Run the dashboard with uvicorn until interrupted (bound to localhost by default: the
    page has no authentication). Bad inputs raise ValueError before anything is served.
    uvicorn runs the app's shutdown on SIGINT and SIGTERM, which writes the last checkpoint;
    after SIGKILL the records since the previous one stay unsigned."""
    import uvicorn

    check_startup(town, host, port, db, key=key, witness=witness,
                  checkpoint_every=checkpoint_every)
    app = create_app(agent, model, town, db, drive, key_path=key,
                     checkpoint_every=checkpoint_every, witness_out=witness, traffic=traffic,
                     far_signals=far_signals)
    # uvloop and httptools (C) instead of asyncio and h11 (pure Python), and no access log:
    # on 2 cores the event loop's own work per request is what 20 passengers wait for.
    uvicorn.run(app, host=host, port=port, log_level="info", loop="uvloop", http="httptools",
                access_log=False)
