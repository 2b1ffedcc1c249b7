"""The camera with traffic: what a viewer sees of lights, pedestrians and cars, and what the
ID pass says it sees. Real rendering (llvmpipe) and real SUMO traffic where it matters;
actors placed by hand are plain `Actors` rows, which is all the camera is ever given."""

from __future__ import annotations

import colorsys
import dataclasses
import hashlib
import math

import numpy as np
import pytest

from whydrive.sensors.birdseye import LIGHT_COLOURS, BirdsEyeView
from whydrive.sensors.camera import Camera, benchmark_fps, render_route_frame, route_capture
from whydrive.sensors.town_props import light_lamps
from whydrive.world.town import Town
from whydrive.world.traffic import CAR, PEDESTRIAN, Actors, Traffic, TrafficConfig

W, H = 640, 480

STATIC_FRAME_SHA256 = "cd0cc98f5370632c7f126bd7a554bb5e9bc45eefd6b8eccbff91e8d3b7826e2e"
"""`render_route_frame(town01, 1, 120.0)` rendered before traffic reached the camera (Mesa
22.3.6 llvmpipe): frames without traffic stay bit for bit what they were."""


def actors(*rows: tuple[int, float, float, float, float, float, float, int]) -> Actors:
    """Actors from rows (kind, x, y, yaw, speed, length, width, colour), all active."""
    n = len(rows)
    kind, x, y, yaw, speed, length, width, colour = (np.array(c, dtype=float)
                                                     for c in zip(*rows, strict=True))
    return Actors(np.arange(n, dtype=np.int32), kind.astype(np.int8), np.ones(n, bool), x, y,
                  yaw, speed, length, width, colour.astype(np.int8))


def pedestrian(x: float, y: float, yaw: float, speed: float = 1.3, colour: int = 0) -> tuple:
    return (PEDESTRIAN, x, y, yaw, speed, 0.3, 0.5, colour)


def car(x: float, y: float, yaw: float, colour: int = 3) -> tuple:
    return (CAR, x, y, yaw, 0.0, 4.5, 1.8, colour)


def project(cam: Camera, pose: tuple[float, float, float], point) -> tuple[float, float]:
    """Frame pixel (column, row) of a world point."""
    mvp, _ = cam.matrices(*pose)
    c = mvp @ np.r_[point, 1.0]
    return (c[0] / c[3] + 1) * cam.width / 2, (c[1] / c[3] + 1) * cam.height / 2


@pytest.fixture(scope="module")
def cam(town01: Town):
    with Camera(town01, W, H) as c:
        yield c


# ---- frames without traffic ------------------------------------------------------------------


def test_frames_without_traffic_are_as_before(cam: Camera, town01: Town) -> None:
    static = render_route_frame(town01, 1, 120.0)
    assert hashlib.sha256(static.tobytes()).hexdigest() == STATIC_FRAME_SHA256
    np.testing.assert_array_equal(render_route_frame(town01, 1, 120.0, traffic="none"), static)
    # A camera that has drawn traffic draws the static town as a fresh one does.
    pose = (1.75, 30.0, math.pi / 2)
    before = cam.render(*pose)
    cam.capture(*pose, actors(car(1.75, 45.0, -math.pi / 2), pedestrian(0.0, 40.0, 0.0)))
    np.testing.assert_array_equal(cam.render(*pose), before)
    empty = cam.capture(*pose)
    np.testing.assert_array_equal(empty.image, before)
    assert len(empty.actors) == 0
    # Preset "none" hands the camera no actors, no lights and no crossings.
    with Traffic.create(town01) as none:
        shot = cam.capture(*pose, none.actors(), none.lights(), none.crossings)
    np.testing.assert_array_equal(shot.image, before)


# ---- lights ----------------------------------------------------------------------------------


def lamp_colour(img: np.ndarray, cam: Camera, pose, centre) -> tuple[float, float, float]:
    """Hue, saturation and value of the brightest pixel at a lamp's centre (3x3 window)."""
    u, v = project(cam, pose, centre)
    win = img[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2].reshape(-1, 3) / 255.0
    return colorsys.rgb_to_hsv(*win[win.sum(1).argmax()])


def test_a_red_light_is_red_and_a_green_light_green(cam: Camera, town01: Town) -> None:
    with Traffic.create(town01, TrafficConfig(lights=True), seed=0) as tr:
        k, light = next((k, lt) for k, lt in enumerate(tr.lights()) if lt.prop >= 0)
        p = town01.props[light.prop]
        red, _, green = light_lamps(p.x, p.y, p.yaw, p.height)[0]
        h = light.heading
        # In the approach lane, 15 m before the stop line, looking down the lane.
        pose = (light.stop_line[0] - 15 * math.cos(h), light.stop_line[1] - 15 * math.sin(h), h)
        seen = {}
        for state in ("r", "G"):
            for _ in range(3000):  # a junction's cycle is about 50 s
                if tr.lights()[k].state == state:
                    break
                tr.step()
            assert tr.lights()[k].state == state
            img = cam.render(*pose, lights=tr.lights())
            seen[state] = (lamp_colour(img, cam, pose, red), lamp_colour(img, cam, pose, green))
    (red_hue, red_sat, red_val), (_, _, off_val) = seen["r"][0], seen["r"][1]
    assert (red_hue < 0.04 or red_hue > 0.96) and red_sat > 0.7 and red_val > 0.7
    assert off_val < 0.3  # the green lamp is dark while the light is red
    (_, _, off_val), (green_hue, green_sat, green_val) = seen["G"]
    assert 0.28 < green_hue < 0.45 and green_sat > 0.6 and green_val > 0.7
    assert off_val < 0.3


# ---- what the ID pass says -------------------------------------------------------------------


def test_a_pedestrian_on_the_crossing_covers_the_box_it_is_given(cam: Camera,
                                                                  town01: Town) -> None:
    with Traffic.create(town01, TrafficConfig(lights=True), seed=0) as tr:
        crossings = tr.crossings
    c = crossings[0]
    (ax, ay), (bx, by) = c.shape[0], c.shape[-1]
    mid = np.array([(ax + bx) / 2, (ay + by) / 2])
    centre = np.array(town01.junction_by_id[c.junction].center)
    away = (mid - centre) / np.linalg.norm(mid - centre)  # along the arm, out of the junction
    h = math.atan2(-away[1], -away[0])  # driving towards the junction
    right = np.array([math.sin(h), -math.cos(h)])
    eye = mid + 15.0 * away + town01.lane_width / 2 * right
    ped = mid + town01.lane_width / 2 * right  # on the zebra, in the camera's lane
    pose = (float(eye[0]), float(eye[1]), h)
    walking = math.atan2(by - ay, bx - ax)
    plain = cam.render(*pose, crossings=crossings).astype(int)
    shot = cam.capture(*pose, actors(pedestrian(*ped, walking)), crossings=crossings)
    seen = shot.actors
    assert seen.in_view[0] and seen.visible[0] > 0.95
    assert seen.distance_m[0] == pytest.approx(15.0, abs=0.5)
    x0, y0, x1, y1 = seen.box[0]
    figure = np.abs(shot.image.astype(int) - plain).sum(2) > 30
    rows, cols = np.nonzero(figure)
    inside = (cols >= x0 - 1) & (cols <= x1 + 1) & (rows >= y0 - 1) & (rows <= y1 + 1)
    assert figure.sum() > 150 and inside.mean() > 0.98
    # The box is the figure's: as tall, and not much wider than its swinging limbs.
    assert rows.max() - rows.min() == pytest.approx(y1 - y0, rel=0.12)
    assert figure.sum() > 0.3 * (x1 - x0) * (y1 - y0)
    # The zebra is drawn: white stripes across the lane at the pedestrian's feet.
    u, v = project(cam, pose, np.r_[ped + 1.0 * away, 0.0])
    assert plain[int(v), int(u) - 20:int(u) + 21].min(1).max() > 180


def building_in_sight(town: Town) -> tuple[tuple[float, float, float], np.ndarray, float]:
    """A pose on a road facing a tall building 10-25 m away, the building's centre, and how
    far past its centre its far wall is along the line of sight."""
    for p in town.props:
        if p.kind != "building" or p.height < 6.0:
            continue
        for ln in town.lanes:
            for s in np.linspace(0.0, ln.length, 8):
                x, y = ln.piece.point_at(float(s))
                d = math.hypot(p.x - x, p.y - y)
                if 10.0 < d < 25.0:
                    return (x, y, math.atan2(p.y - y, p.x - x)), np.array([p.x, p.y]), \
                        math.hypot(p.length, p.width) / 2
    raise AssertionError("no building near a road")


def test_a_car_hidden_behind_a_building_is_not_visible(cam: Camera, town01: Town) -> None:
    pose, centre, reach = building_in_sight(town01)
    ray = np.array([math.cos(pose[2]), math.sin(pose[2])])
    behind = centre + (reach + 4.0) * ray
    eye = np.array(pose[:2])
    ahead = eye + 6.0 * ray  # between the camera and the building: in plain view
    side = pose[2] + math.pi / 2
    hidden = cam.capture(*pose, actors(car(*behind, side))).actors
    assert hidden.in_view[0] and hidden.box_px[0] > 500  # in the frame, just out of sight
    assert hidden.visible[0] < 0.05
    seen = cam.capture(*pose, actors(car(*ahead, side))).actors
    assert seen.visible[0] > 0.9
    # Out of the frame altogether: behind the camera.
    gone = cam.capture(*pose, actors(car(*(eye - 10.0 * ray), side))).actors
    assert not gone.in_view[0] and gone.visible[0] == 0.0 and math.isinf(gone.distance_m[0])


def test_actors_hide_each_other(cam: Camera) -> None:
    pose = (1.75, 30.0, math.pi / 2)
    front, back = car(1.75, 40.0, math.pi / 2, 4), car(1.75, 50.0, math.pi / 2, 0)
    alone = cam.capture(*pose, actors(back)).actors
    both = cam.capture(*pose, actors(front, back)).actors
    assert alone.visible[0] > 0.95
    assert both.visible[0] > 0.95 and both.visible[1] < 0.5
    assert both.box_px[1] == alone.box_px[0]  # the box itself is the same either way


# ---- the library functions behind the commands -----------------------------------------------


def test_a_route_frame_with_busy_traffic(town01: Town) -> None:
    shot = route_capture(town01, 1, 120.0, traffic="busy", warmup_s=5.0)
    seen = shot.actors
    assert len(seen) == TrafficConfig.preset("busy").n_actors
    assert seen.in_view.any() and (seen.visible[seen.in_view] > 0.5).any()
    static = render_route_frame(town01, 1, 120.0)
    assert (shot.image != static).any()
    x0, y0, x1, y1 = seen.box[seen.in_view].T
    assert (x0 >= 0).all() and (x1 <= W).all() and (y0 >= 0).all() and (y1 <= H).all()


def test_birdseye_draws_the_traffic(town01: Town) -> None:
    view = BirdsEyeView(town01)
    pose = (1.75, 30.0, math.pi / 2)
    plain = view.render(*pose, heading_up=False).astype(int)
    red_car = actors(car(1.75, 45.0, math.pi / 2, colour=3))
    with Traffic.create(town01, TrafficConfig(lights=True), seed=0) as tr:
        lights, crossings = tr.lights(), tr.crossings
    img = view.render(*pose, heading_up=False, actors=red_car, lights=lights,
                      crossings=crossings).astype(int)
    changed = np.abs(img - plain).sum(2) > 30
    assert changed.any()
    reddish = (img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert (changed & reddish).sum() >= 6  # the red car
    nearest = min(lights, key=lambda lt: math.dist(lt.stop_line, pose[:2]))
    assert math.dist(nearest.stop_line, pose[:2]) < 30
    dot = np.abs(img - np.array(LIGHT_COLOURS[nearest.state])).sum(2) < 40
    assert dot.sum() >= 3  # the nearest light, as a dot in its state


def test_benchmark_reports_traffic_and_the_static_baseline() -> None:
    out = benchmark_fps("town02", width=160, height=120, frames=10, runs=1, traffic="busy")
    assert out["fps"] > 0 and out["static"]["fps"] > 0 and out["traffic"] == "busy"
    assert out["actors"] == TrafficConfig.preset("busy").n_actors
    assert len(out["runs"]) == len(out["static"]["runs"]) == 1


def test_a_light_head_is_boxed_where_its_lamps_are_and_hidden_when_something_stands_in_front(
        cam: Camera, town01: Town) -> None:
    """`Capture.lights`: the head's box holds its lit lamp's pixels, with its three lamps
    seen; right under it (its stop line 2 m on) the head is above the frame; a pedestrian
    just in front of the camera on the line to the lamps hides them."""
    with Traffic.create(town01, TrafficConfig(lights=True), seed=0) as tr:
        k, light = next((k, lt) for k, lt in enumerate(tr.lights()) if lt.prop >= 0)
        for _ in range(3000):
            if tr.lights()[k].state == "r":
                break
            tr.step()
        lights = tr.lights()
    p = town01.props[light.prop]
    red = light_lamps(p.x, p.y, p.yaw, p.height)[0][0]
    h = light.heading
    back = np.array([math.cos(h), math.sin(h)])

    def pose_at(m: float) -> tuple[float, float, float]:
        return (light.stop_line[0] - m * back[0], light.stop_line[1] - m * back[1], h)

    pose = pose_at(15.0)
    plain = cam.render(*pose).astype(int)  # without traffic: the town's dim lamps
    shot = cam.capture(*pose, lights=lights)
    assert len(shot.lights) == len(lights)
    assert shot.lights.lamps_seen[k] == 3
    assert shot.lights.distance_m[k] == pytest.approx(np.linalg.norm(
        red[:2] - np.array(pose[:2])), abs=1.0)
    x0, y0, x1, y1 = shot.lights.box[k]
    u, v = project(cam, pose, red)
    assert x0 < u < x1 and y0 < v < y1 and (v - y0) < (y1 - y0) / 3  # red is on top
    lit = np.abs(shot.image.astype(int) - plain).sum(2) > 60
    rows, cols = np.nonzero(lit[int(y0) - 8:int(y1) + 8, int(x0) - 8:int(x1) + 8])
    assert len(rows) >= 4
    assert (rows + int(y0) - 8 >= y0 - 1).all() and (rows + int(y0) - 8 <= y1 + 1).all()
    assert (cols + int(x0) - 8 >= x0 - 1).all() and (cols + int(x0) - 8 <= x1 + 1).all()
    under = cam.capture(*pose_at(2.0), lights=lights).lights
    assert np.isnan(under.box[k, 0]) and under.lamps_seen[k] == 0
    # A pedestrian 0.9 m ahead, on the line from the eye to the amber lamp (its head).
    to_lamp = light_lamps(p.x, p.y, p.yaw, p.height)[0][1][:2] - np.array(pose[:2])
    at = np.array(pose[:2]) + 0.9 * to_lamp / np.linalg.norm(to_lamp)
    hidden = cam.capture(*pose, actors(pedestrian(*at, h + math.pi / 2)), lights).lights
    assert hidden.lamps_seen[k] < 3
    assert hidden.box[k] == pytest.approx(shot.lights.box[k])  # hidden, not moved


@pytest.mark.parametrize("name", ["town01", "town02"])
def test_far_signal_heads_stand_off_the_road_across_the_junction(name: str) -> None:
    """`TrafficConfig.far_signals`: every light gets a second pole across its junction, on
    its approach's right, clear of every lane as the town's props are; without it none."""
    town = Town.named(name)
    pts, _ = town.lane_samples(0.5)
    with Traffic.create(town, TrafficConfig(lights=True, far_signals=True), seed=0) as tr:
        lights = tr.lights()
    assert lights and all(lt.far_position is not None for lt in lights)
    for lt in lights:
        far = np.array(lt.far_position)
        assert np.hypot(*(pts - far).T).min() > town.lane_width / 2 + 0.2, lt
        h = np.array([math.cos(lt.heading), math.sin(lt.heading)])
        right = np.array([math.sin(lt.heading), -math.cos(lt.heading)])
        centre = np.array(town.junction_by_id[lt.junction].center)
        beyond = (far - np.array(lt.stop_line)) @ h
        assert beyond > (centre - np.array(lt.stop_line)) @ h  # past the junction's centre
        assert (far - np.array(lt.stop_line)) @ right > town.lane_width / 2  # on the right
    with Traffic.create(town, TrafficConfig(lights=True), seed=0) as tr:
        assert all(lt.far_position is None for lt in tr.lights())


def test_at_the_stop_line_the_far_head_shows_the_light(cam: Camera, town01: Town) -> None:
    """A metre before the stop line the near head is above the frame; the far head shows
    the light's colour there, and `Capture.lights` says so (its best head)."""
    far_cfg = TrafficConfig(lights=True, far_signals=True)
    with Traffic.create(town01, far_cfg, seed=0) as tr:
        k = next(k for k, lt in enumerate(tr.lights()) if lt.prop >= 0)
        for _ in range(3000):
            if tr.lights()[k].state == "r":
                break
            tr.step()
        lights = tr.lights()
    light = lights[k]
    h = light.heading
    pose = (light.stop_line[0] - math.cos(h), light.stop_line[1] - math.sin(h), h)
    bare = tuple(dataclasses.replace(lt, far_position=None) for lt in lights)
    assert cam.capture(*pose, lights=bare).lights.lamps_seen[k] == 0
    shot = cam.capture(*pose, lights=lights)
    assert shot.lights.lamps_seen[k] == 3
    red = light_lamps(*light.far_position, h, 4.5)[0][0]
    hue, sat, val = lamp_colour(shot.image, cam, pose, red)
    assert (hue < 0.04 or hue > 0.96) and sat > 0.7 and val > 0.6
    x0, y0, x1, y1 = shot.lights.box[k]
    u, v = project(cam, pose, red)
    assert x0 < u < x1 and y0 < v < y1


def test_traffic_of_names_a_preset_and_adds_far_heads_only_to_lights():
    from whydrive.world.traffic import PRESETS, traffic_of

    assert traffic_of("busy") == "busy"  # saved configs read as before far heads existed
    far = traffic_of("busy", far_signals=True)
    assert far.far_signals and far == dataclasses.replace(PRESETS["busy"], far_signals=True)
    with pytest.raises(ValueError, match="far_signals is set with traffic none"):
        traffic_of("none", far_signals=True)


def test_traffic_of_changes_a_presets_walker_counts_and_nothing_else():
    from whydrive.world.traffic import PRESETS, traffic_of

    assert traffic_of("busy", pedestrians=None, jaywalkers=None) == "busy"
    more = traffic_of("busy", jaywalkers=30)
    assert more == dataclasses.replace(PRESETS["busy"], jaywalkers=30)
    both = traffic_of("light", far_signals=True, pedestrians=0)
    assert both == dataclasses.replace(PRESETS["light"], far_signals=True, pedestrians=0)
    with pytest.raises(ValueError, match="jaywalkers is set with traffic none"):
        traffic_of("none", jaywalkers=3)
    with pytest.raises(ValueError, match="TrafficConfig.jaywalkers is -1"):
        traffic_of("busy", jaywalkers=-1)
    with pytest.raises(ValueError, match="traffic count 'bikes' is unknown"):
        traffic_of("busy", bikes=2)
