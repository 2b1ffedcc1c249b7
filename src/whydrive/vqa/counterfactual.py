"""Re-rendering a recorded frame with its cause taken away.

A drive is deterministic given its config and episode seed (the env, SUMO's traffic and a
stateless driver's policy), so an episode is replayed tick by tick exactly as it was
recorded; at the frames asked for, the camera renders the scene twice: as it was (checked
against the logged frame) and with one intervention: an actor removed (its row made
inactive, so neither the colour nor the ID pass draws it) or a light switched to green.
The ego's pose, the camera, the appearance and every other actor stay as they were.

`replay_interventions` yields, per asked frame, the original render, each intervention's
render and the mean absolute difference between the original render and the logged JPEG
(a replay that drifted from the recording shows up there). With `whole` it also renders
each removal widened to its whole hazard (`whole_hazard`, found by the env's own hazard
features): the driver's observation with the lead car taken out has no car ahead, while
the picture without that one car may show the next car of its queue in the same place.
With `relabel` it also asks the driver's own policy why the car would act as it does in
the world the intervention leaves (`agent.causes.causes_of` on the observation with that
hazard taken out): the cause of the re-rendered frame, by the same definition as the
logged one. The scene dataset trains on
such frames (`dataset.scene`, `BuildConfig.counterfactual`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whydrive.drivelog.reader import DriveLog

LIGHT_CAUSES = ("red_light",)
ACTOR_CAUSES = ("lead_car", "pedestrian", "parked_car")


@dataclass(frozen=True)
class Intervention:
    """`remove` an actor (its row in `Actors`) or make a light (its index in
    `Traffic.lights()`) `green`; `hazard`, where known, is the cause it takes away (one of
    `agent.causes.HAZARDS`), which `relabel` needs."""

    kind: str
    target: int
    hazard: str = ""
    also: tuple[int, ...] = ()
    """Further actor rows removed with `target`: the rest of its hazard (`whole_hazard`)."""

    def __post_init__(self) -> None:
        if self.kind not in ("remove", "green"):
            raise ValueError(f"intervention is {self.kind!r}, expected remove or green")
        if self.also and self.kind != "remove":
            raise ValueError(f"intervention {self.kind} {self.target} removes actors "
                             f"{list(self.also)}; only a removal can")

    @classmethod
    def for_cause(cls, cause: str, actor_id: int) -> Intervention | None:
        if actor_id < 0:
            return None
        if cause in LIGHT_CAUSES:
            return cls("green", actor_id, cause)
        if cause in ACTOR_CAUSES:
            return cls("remove", actor_id, cause)
        return None


@dataclass
class Rendered:
    episode: int
    frame: int
    original: np.ndarray
    variants: dict[Intervention, np.ndarray]
    logged_diff: float
    """Mean absolute difference (0-255) between `original` and the logged JPEG."""
    causes: dict[Intervention, tuple[str, int] | None] = dataclasses.field(
        default_factory=dict)
    """With `relabel`: per intervention, (cause, its actor id) of the car's action in the
    world without the hazard (`relabelled_cause`); without `whole`, None where the hazard
    is wider than the one actor, since the picture then keeps what the observation lost."""
    wholes: dict[Intervention, Intervention] = dataclasses.field(default_factory=dict)
    """With `whole`: per intervention asked for, the one that takes its whole hazard away
    (`whole_hazard`; rendered among `variants` where it removes more)."""


WHOLE_HAZARD_MAX = 16
"""At most this many actors taken out for one hazard (a queue as long as the lead car's range
holds about 8 cars)."""

_SLOTS = {"lead_car": ("lead_car",), "parked_car": ("parked_car",),
          "pedestrian": ("pedestrian", "walker")}
"""The `info` entries each actor hazard fills: `agent.causes.remove_hazard` empties them
all (a pedestrian standing in the path and one walking into it are one hazard)."""


def whole_hazard(hazards, i: int, v: float, iv: Intervention) -> Intervention:
    """`iv` widened to what the observation's removal of its hazard takes away
    (`agent.causes.remove_hazard`), so that the picture and the driver's observation get
    the same intervention: the env's own hazard finder (`RouteHazards.found_without`, at
    route index `i` and speed `v`) asked again with the actors found so far taken out,
    until the hazard's slots are empty. With a lead car, the rest of its queue (the cars
    in the route's path ahead within the lead car's range, round a bend too, and not the
    oncoming ones); with a pedestrian, every one the path would hold in turn. A light,
    or an actor alone in its hazard, is `iv` itself."""
    if iv.kind != "remove" or iv.hazard not in ACTOR_CAUSES:
        return iv
    removed = [iv.target]
    while len(removed) <= WHOLE_HAZARD_MAX:
        found = hazards.found_without(i, v, removed)
        more = [int(found[s]["id"]) for s in _SLOTS[iv.hazard] if found[s] is not None]
        if not more:
            break
        removed.extend(dict.fromkeys(more))
    return dataclasses.replace(iv, also=tuple(removed[1:])) if len(removed) > 1 else iv


def relabelled_cause(probe, obs: np.ndarray, info: dict, iv: Intervention, env_config
                     ) -> tuple[str, int]:
    """Why the driver (`probe`) would act as it does with `iv`'s hazard gone from its
    observation: (cause, its actor id). That is the cause of the picture with the whole
    hazard removed (`whole_hazard`), not of one with a queued car or a second pedestrian
    left standing in its place."""
    from whydrive.agent.causes import HAZARDS, cause_actor, causes_of, remove_hazard

    if iv.hazard not in HAZARDS:
        raise ValueError(f"intervention {iv} names no hazard; expected one made by "
                         f"Intervention.for_cause")
    c = causes_of(probe, remove_hazard(obs, iv.hazard, env_config), env_config)
    return c.cause, cause_actor(c.cause, info)


def _apply(iv: Intervention | None, actors, lights):
    if iv is None:
        return actors, lights
    if iv.kind == "remove":
        active = np.array(actors.active, copy=True)
        for i in (iv.target, *iv.also):
            if 0 <= i < len(active):
                active[i] = False
        active.setflags(write=False)
        return dataclasses.replace(actors, active=active), lights
    lights = tuple(dataclasses.replace(li, state="G") if k == iv.target else li
                   for k, li in enumerate(lights))
    return actors, lights


def replayed(env, policy, reset, seed: int, every: int, frames: Collection[int]
             ) -> Iterator[tuple[int, np.ndarray, dict]]:
    """Drive a fresh episode of `env` from `seed` with `policy` (and its `reset`), as the
    drive recorded it, yielding (frame, observation, info) at each of `frames` (frame k is
    tick k * `every`); it stops after the last one or where the episode ends. The env holds
    the traffic and hazards of that moment while the caller has the frame."""
    obs, info = env.reset(seed=seed)
    reset()
    tick, last = 0, max(frames)
    while True:
        if tick % every == 0 and tick // every in frames:
            f = tick // every
            yield f, obs, info
            if f >= last:
                return
        obs, _, terminated, truncated, info = env.step(policy(obs))
        tick += 1
        if terminated or truncated:
            return


def replay_interventions(drive: str | Path, wanted: dict[int, dict[int, list[Intervention]]],
                         relabel: Collection[tuple[int, int]] = (),
                         whole: bool = False) -> Iterator[Rendered]:
    """Replay the episodes of `wanted` ({episode: {frame: [interventions]}}) of a recorded
    traffic drive and render each wanted frame as recorded and under each intervention;
    at the (episode, frame) pairs in `relabel`, each intervention's cause too
    (`Rendered.causes`); with `whole`, each intervention widened to its whole hazard as
    well (`Rendered.wholes`, `whole_hazard`)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from whydrive.drivelog.drive_config import (
        drive_config_of,
        env_config_of,
        episode_camera,
        make_policy,
    )
    from whydrive.drivelog.frames import FrameReader
    from whydrive.env.town_env import TownDriveEnv
    from whydrive.world.town import Town

    log = DriveLog(drive)
    cfg = drive_config_of(log.info, where=f"{drive}: meta config")
    if cfg.traffic in (None, "none"):
        raise ValueError(f"{drive}: recorded without traffic; interventions need a drive "
                         f"recorded with `whydrive drive --traffic light|busy`")
    town = Town.named(cfg.town)
    env = TownDriveEnv(town, env_config_of(cfg))
    policy, reset = make_policy(cfg)(env.config)
    if relabel:
        from whydrive.agent.causes import probe_for

        probe = probe_for(policy)
    every = max(1, round(30 / cfg.fps))
    camera = None
    tables = {int(r["episode"]): r for r in log.episodes}
    reader = FrameReader()
    try:
        for k in sorted(wanted):
            if k not in tables:
                raise ValueError(f"{drive}: no episode {k} in the drive log")
            frames = wanted[k]
            seed = cfg.episode_seed(k)
            camera, _ = episode_camera(cfg, town, k, camera)
            table = log.table(k).set_index("frame")
            for f, obs, info in replayed(env, policy, reset, seed, every, frames):
                tr = env.traffic
                actors, lights = tr.actors(), tr.lights()
                orig = camera.render(info["x"], info["y"], info["yaw"], actors, lights,
                                     tr.crossings)
                variants, wholes = {}, {}
                for iv in frames[f]:
                    wholes[iv] = whole_hazard(env.hazards, env.i, float(env.car.speed),
                                              iv)
                    for v in dict.fromkeys((iv, wholes[iv]) if whole else (iv,)):
                        if v in variants:
                            continue
                        a, li = _apply(v, actors, lights)
                        variants[v] = camera.render(info["x"], info["y"], info["yaw"], a,
                                                    li, tr.crossings)
                logged = reader.read(log.frame_ref(table.loc[f, "image"]))
                diff = float(np.abs(logged.astype(np.int16) - orig).mean())
                # Without `whole`, the picture keeps the rest of a wider hazard that the
                # relabelled observation has not: no label holds for both.
                causes = {iv: relabelled_cause(probe, obs, info, iv, env.config)
                          if whole or wholes[iv] == iv else None
                          for iv in frames[f]} if (k, f) in relabel else {}
                yield Rendered(k, f, orig, variants, diff, causes,
                               wholes if whole else {})
    finally:
        reader.close()
        if camera is not None:
            camera.close()
        env.close()
