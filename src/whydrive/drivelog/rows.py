"""A recorded frame's row beyond the env's own fields: its longitudinal action and causes,
the traffic's part (the ego's light, the nearest hazards, the rules) and the actors the
frame shows (`drivelog.writer` keeps them)."""

from __future__ import annotations

import numpy as np

from whydrive.config import EnvConfig

ROW_FIELDS = ("maneuver", "lane", "element", "in_junction", "curvature", "curvature_ahead",
              "junction_distance_m", "junction_branch", "prop_left_m", "prop_right_m",
              "speed_mps", "steering", "throttle", "steering_rad", "d_m", "phi_rad", "in_lane",
              "x", "y", "yaw", "t_s", "progress_m", "route_length_m")


def frame_causes(probe, obs, info: dict, longitudinal: str, env_config: EnvConfig) -> dict:
    """A frame's longitudinal action and, where it needs a reason (`EXPLAINED_ACTIONS`), its
    cause by intervention on the driver's policy; else cause "none" and no effects."""
    from whydrive.agent.causes import EXPLAINED_ACTIONS, HAZARDS, cause_actor, causes_of

    row = {"longitudinal_action": longitudinal, "cause_asked": longitudinal in EXPLAINED_ACTIONS}
    if row["cause_asked"]:
        c = causes_of(probe, obs, env_config)
        row.update(cause=c.cause, cause_actor_id=cause_actor(c.cause, info),
                   cause_joint=c.joint, **{f"effect_{h}": c.effects[h] for h in HAZARDS})
    else:
        row.update(cause="none", cause_actor_id=-1, cause_joint=False,
                   **{f"effect_{h}": 0.0 for h in HAZARDS})
    return row


def traffic_row(info: dict) -> dict:
    """The traffic's part of a frame's row: the ego's light, the nearest hazard of each kind
    (distance m, -1 when none; its actor row, -1) and the rules so far."""
    def near(key: str, dist: str) -> tuple[float, int]:
        h = info.get(key)
        return (float(h[dist]), int(h["id"])) if h else (-1.0, -1)

    lead_m, lead_id = near("lead_car", "gap_m")
    ped_m, ped_id = near("pedestrian", "distance_m")
    walker_m, walker_id = near("walker", "distance_m")
    parked_m, parked_id = near("parked_car", "gap_m")
    return {"light_state": info["light_state"], "light_id": int(info["light_id"]),
            "stop_line_m": float(info["stop_line_m"]), "lead_gap_m": lead_m,
            "lead_id": lead_id, "pedestrian_m": ped_m, "pedestrian_id": ped_id,
            "walker_m": walker_m, "walker_id": walker_id, "parked_m": parked_m,
            "parked_id": parked_id, "collision_with": info["collision_with"],
            "red_light_violation": bool(info["red_light_violation"]),
            "red_light_violations": int(info["red_light_violations"]),
            "speed_limit_mps": float(info["speed_limit_mps"]),
            "lateral_accel_mps2": float(info["lateral_accel_mps2"])}


def light_row(lights, light_id: int, rendered: tuple[int, int], size: tuple[int, int]
              ) -> dict:
    """The ego's light's head in the frame (`LightBoxes`, in the pixels of the frame as
    stored): its box, NaN where none is in view (or no light is next), and how many of its
    lamps are seen (0-3). Whether a question about its colour can be answered from the
    frame hangs on these (`whydrive.dataset.scene`)."""
    from whydrive.sensors.degrade import scale_boxes

    box, seen = np.full(4, np.nan), 0
    if 0 <= light_id < len(lights):
        box, seen = np.asarray(lights.box[light_id], dtype=np.float64), int(
            lights.lamps_seen[light_id])
        if rendered != size and not np.isnan(box[0]):
            box = scale_boxes(box[None], rendered, size)[0]
    return {"light_x0": float(box[0]), "light_y0": float(box[1]), "light_x1": float(box[2]),
            "light_y1": float(box[3]), "light_lamps_seen": seen}


def resized_boxes(boxes, rendered: tuple[int, int], size: tuple[int, int]):
    """The ID pass's `ActorBoxes` of a frame rendered at `rendered`, in the pixels of the
    frame resampled to `size`."""
    import dataclasses

    from whydrive.sensors.degrade import scale_boxes

    area = size[0] * size[1] / (rendered[0] * rendered[1])
    return dataclasses.replace(boxes, box=scale_boxes(boxes.box, rendered, size),
                               box_px=np.rint(boxes.box_px * area).astype(boxes.box_px.dtype),
                               visible_px=np.rint(boxes.visible_px * area).astype(
                                   boxes.visible_px.dtype))


def actor_rows(boxes, info: dict, colours) -> list[dict]:
    """The actors a frame shows (their box in the frame), for the episode's actors table;
    `colours`: each actor's colour index (`Actors.colour`)."""
    a = info["actors"]
    rows = []
    for i in np.flatnonzero(boxes.in_view & np.asarray(a["active"])).tolist():
        x0, y0, x1, y1 = (float(v) for v in boxes.box[i])
        rows.append({"actor": int(a["id"][i]), "kind": a["kind"][i],
                     "colour": int(colours[i]),
                     "x0": x0, "y0": y0, "x1": x1, "y1": y1,
                     "box_px": int(boxes.box_px[i]), "visible_px": int(boxes.visible_px[i]),
                     "visible": float(boxes.visible[i]),
                     "distance_m": float(boxes.distance_m[i]), "x_m": float(a["x"][i]),
                     "y_m": float(a["y"][i]), "yaw_rad": float(a["yaw"][i]),
                     "speed_mps": float(a["speed"][i])})
    return rows
