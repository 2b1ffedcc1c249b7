"""Traffic lights: what a light shows (`Light`, `LIGHT_STATES`), where a junction's far
head stands (`far_signal_position`) and SUMO's actuated program built from a junction's
fixed one (`actuated_phases`). `whydrive.world.traffic.sim` draws and runs them."""

from __future__ import annotations

import math
from dataclasses import dataclass

from whydrive.world.sumo_net import LaneIndex
from whydrive.world.traffic.config import TrafficConfig

LIGHT_STATES = ("G", "y", "r")
"""A light shows green, yellow or red."""


def actuated_phases(fixed: list[tuple[float, str]], cfg: TrafficConfig, walk: bool
                    ) -> list[tuple[float, str, float, float, tuple[int, ...]]]:
    """SUMO's actuated program for one junction from its fixed one (per approach green,
    yellow, all red; then walk and walk clearance): rows (duration, state, minDur, maxDur,
    next phases). Rows 0..n-1 are the approaches' greens (min `min_green_s`, max the fixed
    green's length), row n the walk phase (fixed length); then one yellow + all-red pair
    per (green, next green). A green may go on to any approach later in the cycle, or to
    the walk: SUMO picks the first with a car on its detector (skipping approaches nobody
    waits at), the next in order when nobody waits anywhere. The walk comes every cycle,
    so pedestrians wait at most one cycle; without crossings the cycle wraps round."""
    n = (len(fixed) - (2 if walk else 0)) // 3
    rows: list[list] = []
    for i in range(n):
        g, state = fixed[3 * i]
        rows.append([g, state, min(cfg.min_green_s, g), g, ()])
    if walk:
        w, state = fixed[3 * n]
        rows.append([w, state, w, w, ()])
    all_red = "r" * len(fixed[0][1])

    def transition(src: int, dst: int) -> int:
        first = len(rows)
        if src < n:
            rows.append([cfg.yellow_s, fixed[3 * src + 1][1], cfg.yellow_s, cfg.yellow_s,
                         (first + 1,)])
            red = cfg.walk_all_red_s if walk and dst == n else cfg.all_red_s
            rows.append([red, all_red, red, red, (dst,)])
        else:  # the walk's clearance: everyone red
            rows.append([cfg.walk_clear_s, all_red, cfg.walk_clear_s, cfg.walk_clear_s,
                         (dst,)])
        return first

    for i in range(n):
        targets = list(range(i + 1, n)) + ([n] if walk else list(range(i)))
        rows[i][4] = tuple(transition(i, m) for m in targets)
    if walk:
        rows[n][4] = tuple(transition(n, m) for m in range(n))
    return [tuple(r) for r in rows]


@dataclass(frozen=True)
class Light:
    """The traffic light of one junction approach, as it shows now.

    `lane`: the approach lane it controls (highway-env index); `position`: its pole (the
    traffic-light prop `prop`, or the right curb at the stop line where the approach has no
    prop, prop -1); `stop_line`: the centre of the stop line, where the lane enters the
    junction; `heading`: the approach's direction of travel; `state`: 'G', 'y' or 'r';
    `far_position`: where a second head of the same light stands, across the junction on
    the approach's right (`TrafficConfig.far_signals`), or None.
    """

    junction: str
    lane: LaneIndex
    position: tuple[float, float]
    prop: int
    stop_line: tuple[float, float]
    heading: float
    state: str
    far_position: tuple[float, float] | None = None


FAR_SIGNAL_BEYOND_M = 1.5
"""Where the road goes on across the junction, a far head's pole stands this far beyond
the junction's far edge."""


def far_signal_position(centre: tuple[float, float], stop_line: tuple[float, float],
                        heading: float, near: tuple[float, float], road_on: bool,
                        lane_width: float) -> tuple[float, float]:
    """Where the far head of an approach's light stands, as far to the right of the
    approach's lane (`stop_line` is at its centre) as its near pole (`near`). Where the
    road goes on across the junction (`road_on`: an approach comes the other way), beyond
    the junction's far edge, which lies as far past the centre as the stop line lies
    before it; where it ends there (the stem of a T), on the far sidewalk: as far past the
    centre as the near pole is right of the road's centre line, which puts it as far
    behind the far curb as the near one is behind its own."""
    d = (math.cos(heading), math.sin(heading))
    right = (math.sin(heading), -math.cos(heading))
    to_centre = (centre[0] - stop_line[0]) * d[0] + (centre[1] - stop_line[1]) * d[1]
    side = (near[0] - stop_line[0]) * right[0] + (near[1] - stop_line[1]) * right[1]
    along = (2.0 * to_centre + FAR_SIGNAL_BEYOND_M if road_on
             else to_centre + side + lane_width / 2)
    return (float(stop_line[0] + along * d[0] + side * right[0]),
            float(stop_line[1] + along * d[1] + side * right[1]))
