"""The dashboard's load benchmark: N clients asking questions concurrently against a server.

The bar (whydrive issue 8): 20 clients for 60 s, no errors, p95 answer latency <= 150 ms.
Each client asks, waits for the answer, and asks again at once (a closed loop), so this is the
worst case for a car full of impatient passengers, not a paced one.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from whydrive.serve.engine import SUGGESTED_QUESTIONS


class _Connection:
    """One keep-alive HTTP/1.1 connection, written by hand on asyncio streams: the clients
    share the server's 2 cores, and a general-purpose client library spent more of them per
    request than the server's event loop did, which would be measured as answer latency."""

    def __init__(self, url: str) -> None:
        u = urlsplit(url)
        self.host, self.port = u.hostname or "127.0.0.1", u.port or 80
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post_json(self, path: str, obj: dict, timeout: float) -> tuple[int, dict]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        body = json.dumps(obj).encode()
        head = (f"POST {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
                f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n")
        try:
            self.writer.write(head.encode() + body)
            await self.writer.drain()
            return await asyncio.wait_for(self._response(), timeout)
        except BaseException:
            self.close()
            raise

    async def _response(self) -> tuple[int, dict]:
        head = (await self.reader.readuntil(b"\r\n\r\n")).decode("latin-1").split("\r\n")
        status = int(head[0].split()[1])
        headers = dict(h.split(":", 1) for h in head[1:] if ":" in h)
        headers = {k.strip().lower(): v.strip() for k, v in headers.items()}
        payload = await self.reader.readexactly(int(headers.get("content-length", "0")))
        if headers.get("connection", "").lower() == "close":
            self.close()
        return status, json.loads(payload) if payload else {}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


SCENE_QUESTIONS = ("Why is the car stopping?", "What is the car doing?",
                   "What colour is the light?", "How many cars can you see?",
                   "Is there a pedestrian on the road?")
"""What passengers ask a scene explainer (`--traffic`): the dashboard's scene suggestions."""


async def _client(url: str, until: float, k: int, lat: list[float], errors: list[str],
                  questions: tuple[str, ...] = SUGGESTED_QUESTIONS) -> None:
    conn = _Connection(url)
    i = k
    try:
        while time.monotonic() < until:
            q = questions[i % len(questions)]
            i += 1
            t = time.perf_counter()
            try:
                status, body = await conn.post_json("/api/ask", {"question": q}, 30.0)
            except (OSError, ValueError, asyncio.IncompleteReadError, TimeoutError) as e:
                errors.append(repr(e))
                continue
            if status != 200 or "top5" not in body:
                errors.append(f"{status}: {str(body)[:100]}")
                continue
            lat.append((time.perf_counter() - t) * 1e3)
    finally:
        conn.close()


async def run_load(url: str = "http://127.0.0.1:8000", clients: int = 20,
                   duration_s: float = 60.0,
                   questions: tuple[str, ...] = SUGGESTED_QUESTIONS) -> dict:
    """Run the load and return {clients, requests, errors, latency_ms_p50/p95/max}."""
    lat: list[float] = []
    errors: list[str] = []
    # One untimed question first: the server may still be loading its sentence encoder
    # or encoding its first frame, which is start-up time, not answer latency.
    first = _Connection(url)
    status, body = await first.post_json("/api/ask", {"question": questions[0]}, 120.0)
    first.close()
    if status != 200:
        raise RuntimeError(f"{url}/api/ask answered {status}: {str(body)[:200]}")
    until = time.monotonic() + duration_s
    await asyncio.gather(*(_client(url, until, k, lat, errors, questions)
                           for k in range(clients)))
    a = np.asarray(lat) if lat else np.asarray([float("nan")])
    return {"clients": clients, "requests": len(lat) + len(errors), "errors": len(errors),
            "latency_ms_p50": round(float(np.percentile(a, 50)), 1),
            "latency_ms_p95": round(float(np.percentile(a, 95)), 1),
            "latency_ms_max": round(float(a.max()), 1), "first_errors": errors[:3]}


def _serve(model: str, agent: str, town: str, port: int, db: str, traffic: str = "none"):
    """Start `whydrive serve` in its own process and wait until it shows a frame."""
    import subprocess
    import sys
    import urllib.request

    for suffix in ("", "-wal", "-shm"):
        Path(db + suffix).unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "whydrive.cli", "serve", "--agent", agent,
                             "--model", model, "--town", town, "--port", str(port),
                             "--db", db, "--traffic", traffic], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"whydrive serve exited: {proc.stderr.read().decode()[-500:]}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=2) as r:
                if "frame_id" in json.loads(r.read()):
                    return proc
        except OSError:
            pass
        time.sleep(1.0)
    proc.kill()
    raise RuntimeError("whydrive serve did not show a frame within 180 s")


def main(argv: list[str] | None = None) -> None:
    import argparse
    import statistics

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    # The README's figure is the median of 3 runs: the plain command is to give it.
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of --duration each; latencies are their medians (default 3)")
    ap.add_argument("--serve", metavar="MODEL_DIR",
                    help="start `whydrive serve` with this VQA checkpoint first (on --port), "
                         "and verify its forensic log afterwards")
    ap.add_argument("--agent", default="models/agent-town01")
    ap.add_argument("--town", default="town02")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--db", default="/tmp/whydrive-load.db")
    ap.add_argument("--traffic", default="none", choices=("none", "light", "busy"),
                    help="the live drive's traffic; with traffic the clients ask the scene "
                         "questions (SCENE_QUESTIONS)")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error(f"--repeats is {a.repeats}, expected at least 1")
    proc = _serve(a.serve, a.agent, a.town, a.port, a.db, a.traffic) if a.serve else None
    questions = SCENE_QUESTIONS if a.traffic != "none" else SUGGESTED_QUESTIONS
    url = f"http://127.0.0.1:{a.port}" if proc else a.url
    try:
        runs = [asyncio.run(run_load(url, a.clients, a.duration, questions))
                for _ in range(a.repeats)]
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=30)
    out = dict(runs[0]) if len(runs) == 1 else {
        "clients": a.clients, "requests": sum(r["requests"] for r in runs),
        "errors": sum(r["errors"] for r in runs),
        "latency_ms_p95": statistics.median(r["latency_ms_p95"] for r in runs),
        "latency_ms_p50": statistics.median(r["latency_ms_p50"] for r in runs),
        "runs": runs}
    out["repeats"] = len(runs)
    out["median_of"] = (f"{len(runs)} runs of {a.duration:g} s" if len(runs) > 1
                        else f"1 run of {a.duration:g} s (no median)")
    if proc is not None:
        from whydrive.serve.forensic import verify

        ok, msg = verify(a.db)
        out["log_verified"], out["log_verify"] = ok, msg
    print(json.dumps(out))
