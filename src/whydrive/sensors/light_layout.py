"""Where the traffic lights' heads are, as the camera draws them: each light's own head (its
town prop, or a bare pole where the town has none) and the far-side heads of lights that have
one (`Light.far_position`), with their lamps' centres and the way they face. Pure geometry
from the town and the lights, without a GL context: the camera
(`whydrive.sensors.actors.ActorDrawer`) draws from it, and analyses of the frames (what other
heads face the camera) read the same layout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from whydrive.sensors.town_props import light_lamps
from whydrive.world.town import Town
from whydrive.world.traffic.lights import Light

LAMP_OUT_M = 0.01
"""The lamp discs of a light's state sit this far in front of the town mesh's lamps."""


@dataclass(frozen=True, eq=False)
class LightLayout:
    """Per head (each light's own, then the far heads of lights that have one,
    `Light.far_position`): its lamps' centres (3, 3), the yaw they face, its pole's
    position, whether the town mesh has no prop for it (then the camera draws its pole and
    housing too), and the light it shows (`light`, a row of the lights)."""

    key: tuple
    centres: np.ndarray
    yaw: np.ndarray
    position: np.ndarray
    bare: np.ndarray
    light: np.ndarray

    @classmethod
    def of(cls, town: Town, lights: Sequence[Light], key: tuple) -> LightLayout:
        props = town.props
        centres, yaw, bare, position, light = [], [], [], [], []

        def add(k: int, c: np.ndarray, facing: np.ndarray, at, is_bare: bool) -> None:
            centres.append(c)
            yaw.append(math.atan2(facing[1], facing[0]))
            position.append(at)
            bare.append(is_bare)
            light.append(k)

        for k, lt in enumerate(lights):
            p = props[lt.prop] if 0 <= lt.prop < len(props) else None
            if p is not None and p.kind == "traffic_light":
                c, facing = light_lamps(p.x, p.y, p.yaw, p.height, LAMP_OUT_M)
                add(k, c, facing, lt.position, False)
            else:
                c, facing = light_lamps(lt.position[0], lt.position[1], lt.heading, 4.5,
                                        LAMP_OUT_M)
                add(k, c, facing, lt.position, True)
        for k, lt in enumerate(lights):
            if lt.far_position is not None:
                c, facing = light_lamps(*lt.far_position, lt.heading, 4.5, LAMP_OUT_M)
                add(k, c, facing, lt.far_position, True)
        return cls(key, np.array(centres).reshape(-1, 3, 3), np.array(yaw),
                   np.array(position, dtype=np.float64).reshape(-1, 2),
                   np.array(bare, dtype=bool), np.array(light, dtype=np.int64))
