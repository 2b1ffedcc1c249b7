"""Traffic: lights, other cars, parked cars and pedestrians in a town, driven by SUMO.

`Traffic.create(town, cfg, seed)` starts nothing for `TrafficConfig` preset `none` (the
default: today's static towns, at no cost). Otherwise it converts the town to SUMO's network
(`whydrive.world.sumo_net`; SUMO's lane centre lines stay within millimetres of whydrive's)
and runs Eclipse SUMO headless through libsumo, one 200 ms SUMO step every sixth 30 Hz
physics tick (between steps, `actors()` carries each actor on at its speed and heading):

- Traffic lights at every junction with traffic-light props (in the built-in and generated
  towns, every junction: the props are these lights). One approach is green at a time
  (green, yellow, all red), then the zebra crossings get their own walk phase while every
  approach is red, so no two conflicting movements are ever green together. Green and walk
  times and each junction's offset are drawn by seed. By default the programs are SUMO's
  actuated ones (`TrafficConfig.signals`): SUMO's induction loops before each stop line
  (which see the ego too) skip an approach nobody waits at and hold a green while cars keep
  coming, up to the drawn length; the walk phase comes every cycle. "fixed" runs every
  phase for its drawn length. (Every junction of the towns is signalised and T-junctions
  serve one approach at a time, so fixed cycles of about 50 s keep a car waiting some 20 s
  at each: `benchmarks/expert_traffic.py` compares the two.)
- Other cars, which SUMO drives (Krauss car following, right of way, lights) on endless
  random walks over the roads. The ego car is whydrive's: `step` moves SUMO's copy of it to
  the pose whydrive gives (`vehicle.moveToXY`), so SUMO's cars and pedestrians react to it.
- Pedestrians, which SUMO walks (striping model) along the sidewalks and over the zebras
  on their walk phase, at 1.0-1.8 m/s drawn per person; and a few jaywalkers
  (`whydrive.world.pedestrians`), whydrive's own walkers who cross mid-block now and then,
  for whom SUMO's cars stop through an obstacle put on each lane while they are on the road.
- Parked cars, static and whydrive's own: along the curbs of straight road pieces, away from
  junctions, half up on the curb so that their road-side flank stays
  `TrafficConfig.parked_inset_m` (1.15 m) off the lane centre: a car keeping its lane passes
  them, which a 3.5 m lane with no parking strip allows no other way. They stand within the
  sidewalk's road-side 1.2 m, which SUMO's network keeps as a strip nobody uses (only the
  bodies narrow enough to fit there park), so SUMO's pedestrians and the jaywalkers walk
  past them on the outer 0.8 m.

SUMO steps at 5 Hz (`sumo_net.SUMO_DT`, which says why): the ego is placed in SUMO, SUMO
steps and every actor is read back on every sixth tick. Between two steps an actor moves on
at the speed and heading SUMO last gave it; lights switch on SUMO's steps; whydrive's own
jaywalkers, collisions and stop lines run every tick.

Same town, config and seed give the same traffic bit for bit (SUMO is seeded and single
threaded; everything whydrive draws comes from seeded numpy generators).

libsumo runs one simulation per process; `backend="traci"` runs SUMO as a separate process
instead (slower per call, but any number at once).
"""

from whydrive.world.traffic.actors import (
    ACTOR_DTYPE,
    ACTOR_KINDS,
    CAR,
    CAR_BODIES,
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    N_COLOURS,
    PARKED_CAR,
    PEDESTRIAN,
    PEDESTRIAN_LENGTH_M,
    PEDESTRIAN_WIDTH_M,
    Actors,
)
from whydrive.world.traffic.config import COUNTS, PRESETS, TrafficConfig, traffic_of
from whydrive.world.traffic.lights import (
    FAR_SIGNAL_BEYOND_M,
    LIGHT_STATES,
    Light,
    actuated_phases,
    far_signal_position,
)
from whydrive.world.traffic.sim import DT, Traffic, traffic_steps_per_s

__all__ = ["ACTOR_DTYPE", "ACTOR_KINDS", "CAR", "CAR_BODIES", "COUNTS", "DT", "EGO_LENGTH_M",
           "EGO_WIDTH_M", "FAR_SIGNAL_BEYOND_M", "LIGHT_STATES", "N_COLOURS", "PARKED_CAR",
           "PEDESTRIAN", "PEDESTRIAN_LENGTH_M", "PEDESTRIAN_WIDTH_M", "PRESETS", "Actors",
           "Light", "Traffic", "TrafficConfig", "actuated_phases", "far_signal_position",
           "traffic_of", "traffic_steps_per_s"]
