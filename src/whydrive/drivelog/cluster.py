"""Recording on a Ray cluster: each episode is one Ray task (one CPU).

A task drives its episode with the same `EpisodeRecorder` a local worker uses and writes it
into the drive directory itself, atomically (the episode's record is renamed into place
last), so a drive recorded on Ray is the drive recorded locally: episode k depends only on
the config and k. The directory must be one every node sees at the same path (a shared
mount); the head writes `meta/info.json` before any task starts.

Ray keeps its worker processes between tasks, and each keeps its recorder (env, SUMO,
driver, renderer context) in `_RECORDERS`, so the start-up cost of about a second is paid
once per worker process, not once per episode.

Failures: a task that raises (a bad input it met, a renderer it could not open) returns its
one-line cause instead, and the drive stops with it, keeping every finished episode. A
worker process or node that dies takes only its unfinished episode with it: Ray runs the
task again elsewhere (`max_retries`), and a rerun of the same command resumes what is left.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

_RECORDERS: dict[tuple[str, str], object] = {}
"""This worker process's recorders, by (config, drive directory)."""
TASK_RETRIES = 2
"""Times Ray reruns an episode whose worker process died (not one that raised)."""


def _record_episode(cfg, out: str, k: int) -> tuple[str, object]:
    """The Ray task: ("done", frames) or ("error", one-line cause)."""
    from whydrive.drivelog.record import EpisodeRecorder, _one_line

    try:
        key = (repr(cfg), out)
        rec = _RECORDERS.get(key)
        if rec is None:
            for old in _RECORDERS.values():  # another drive's recorder: its GL and SUMO go
                old.close()
            _RECORDERS.clear()
            rec = _RECORDERS[key] = EpisodeRecorder(cfg, out)
        record = rec.record(k)
        return "done", int(record["frames"])
    except Exception as e:
        for rec in _RECORDERS.values():  # a fresh recorder for the next task
            with contextlib.suppress(Exception):  # already failing: the cause is reported
                rec.close()
        _RECORDERS.clear()
        return "error", _one_line(e)


def connect(address: str) -> bool:
    """Join Ray at `address` ("auto": the cluster running on this machine, else a new local
    one with this machine's CPUs). True when this call joined (the caller then leaves with
    `ray.shutdown()`, which also stops a local Ray it started); False when this process was
    connected already."""
    import ray

    if ray.is_initialized():
        return False
    kwargs = dict(include_dashboard=False, log_to_driver=False,
                  configure_logging=True, logging_level="ERROR")
    # A task has one CPU: torch and OpenMP in it get one thread.
    env = {"env_vars": {"OMP_NUM_THREADS": "1"}}
    if address == "auto":
        try:
            ray.init(address="auto", runtime_env=env, **kwargs)
        except ConnectionError:
            ray.init(runtime_env=env, **kwargs)
    else:
        _check_reachable(address)
        try:
            ray.init(address=address, runtime_env=env, **kwargs)
        except ConnectionError as e:
            first = (str(e).splitlines() or [""])[0]
            raise ValueError(f"--ray {address}: no Ray cluster answers there ({first}); "
                             f"expected auto or a running cluster's address") from None
    return True


def _check_reachable(address: str) -> None:
    """Refuse at once an address where nothing listens: Ray itself retries for minutes."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise ValueError(f"--ray {address}: not an address; expected auto or a Ray cluster's "
                         f"host:port")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise ValueError(f"--ray {address}: no Ray cluster answers there ({e.strerror or e}); "
                         f"expected auto or a running cluster's address") from None


def record_on_ray(cfg, out: Path, todo: list[int], prog=None, task=None) -> list[str]:
    """Run `todo`'s episodes as Ray tasks on the cluster `connect` joined; returns the
    failures' causes. On a failure the tasks not yet finished are cancelled; finished
    episodes stay."""
    import ray

    remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_record_episode)
    cfg_ref = ray.put(cfg)
    out_s = str(Path(out).resolve())
    pending = {remote.remote(cfg_ref, out_s, k): k for k in todo}
    causes: list[str] = []
    frames = 0
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                k = pending.pop(ref)
                try:
                    status, value = ray.get(ref)
                except ray.exceptions.RayError as e:  # the task's process died for good
                    status, value = "error", _ray_cause(e, k)
                if status == "error":
                    causes.append(f"episode {k}: {value}")
                else:
                    frames += value
                    if prog is not None:
                        prog.advance(task)
                        prog.update(task, frames=frames)
            if causes and pending:
                for ref in pending:
                    ray.cancel(ref, force=True)
                pending.clear()
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return causes


def _ray_cause(e: BaseException, k: int) -> str:
    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return f"{type(e).__name__}: {text[:200]} (Ray gave up on episode {k} after " \
           f"{TASK_RETRIES} retries)"

