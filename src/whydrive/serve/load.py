"""The dashboard's load benchmark: N clients asking questions concurrently against a server.

The bar (whydrive issue 8): 20 clients for 60 s, no errors, p95 answer latency <= 150 ms.
Each client asks, waits for the answer, and asks again at once (a closed loop), so this is the
worst case for a car full of impatient passengers, not a paced one.
"""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np

from whydrive.serve.engine import SUGGESTED_QUESTIONS


async def _client(c: httpx.AsyncClient, url: str, until: float, k: int,
                  lat: list[float], errors: list[str]) -> None:
    i = k
    while time.monotonic() < until:
        q = SUGGESTED_QUESTIONS[i % len(SUGGESTED_QUESTIONS)]
        i += 1
        t = time.perf_counter()
        try:
            r = await c.post(url + "/api/ask", json={"question": q})
            if r.status_code != 200 or "top5" not in r.json():
                errors.append(f"{r.status_code}: {r.text[:100]}")
                continue
        except httpx.HTTPError as e:
            errors.append(repr(e))
            continue
        lat.append((time.perf_counter() - t) * 1e3)


async def run_load(url: str = "http://127.0.0.1:8000", clients: int = 20,
                   duration_s: float = 60.0) -> dict:
    """Run the load and return {clients, requests, errors, latency_ms_p50/p95/max}."""
    lat: list[float] = []
    errors: list[str] = []
    limits = httpx.Limits(max_connections=clients)
    async with httpx.AsyncClient(timeout=30.0, limits=limits) as c:
        # One untimed question first: the server may still be loading its sentence encoder
        # or encoding its first frame, which is start-up time, not answer latency.
        (await c.post(url + "/api/ask", json={"question": SUGGESTED_QUESTIONS[0]},
                      timeout=120.0)).raise_for_status()
        until = time.monotonic() + duration_s
        await asyncio.gather(*(_client(c, url, until, k, lat, errors)
                               for k in range(clients)))
    a = np.asarray(lat) if lat else np.asarray([float("nan")])
    return {"clients": clients, "requests": len(lat) + len(errors), "errors": len(errors),
            "latency_ms_p50": round(float(np.percentile(a, 50)), 1),
            "latency_ms_p95": round(float(np.percentile(a, 95)), 1),
            "latency_ms_max": round(float(a.max()), 1), "first_errors": errors[:3]}


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--duration", type=float, default=60.0)
    a = ap.parse_args(argv)
    print(json.dumps(asyncio.run(run_load(a.url, a.clients, a.duration))))
