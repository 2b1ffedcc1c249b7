"""The first-person camera: what it shows matches the town's geometry.

Road pixels are found by colour under a fixed look: the "noon" preset with buildings and
fences painted in strong colours, so that the only large grey surface at the asphalt's
brightness is the asphalt (the road's albedo lit by the preset's sun and sky, within its
texture noise).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from whydrive.sensors import Appearance, Camera, benchmark_fps, render_route_frame
from whydrive.sensors.camera import route_pose
from whydrive.sensors.scene import build_scene, sun_light
from whydrive.world.maneuver import Maneuver
from whydrive.world.route import SAMPLE_M, Route
from whydrive.world.town import Town

W, H = 640, 480
HORIZON = H // 2  # the camera looks level: the horizon is the middle row
FAR_BAND = slice(HORIZON + 5, HORIZON + 60)  # ground from ~8 m to ~100 m ahead


ROAD_TEST_LOOK = dataclasses.replace(
    Appearance.preset("noon"), name="noon-coloured",
    building_colors=((0.75, 0.30, 0.20), (0.80, 0.62, 0.20), (0.30, 0.45, 0.75),
                     (0.55, 0.30, 0.60)),
    roof_colors=((0.50, 0.20, 0.15),), fence_color=(0.60, 0.35, 0.10))


@pytest.fixture(scope="module")
def cam(town01: Town):
    with Camera(town01, W, H, appearance=ROAD_TEST_LOOK) as c:
        yield c


def road_mask(img: np.ndarray, app: Appearance) -> np.ndarray:
    """Pixels of lit asphalt: close to the expected colour, and grey."""
    ref = np.asarray(app.road_color) * sun_light(app, np.array([[0.0, 0.0, 1.0]]))[0] * 255
    f = img.astype(int)
    return (np.abs(f - ref).max(axis=2) < 28) & (f.max(axis=2) - f.min(axis=2) < 14)


def first_pose(town: Town, pick, seeds=range(40)):
    """The first route sample (over route seeds) that `pick(route)` returns an index for."""
    for seed in seeds:
        route = Route.random(town, np.random.default_rng(seed))
        i = pick(route)
        if i is not None:
            return route, i
    raise AssertionError("no route has such a point")


def into_maneuver(man: Maneuver, metres: float):
    def pick(route: Route) -> int | None:
        m = route.maneuver
        k = int(metres / SAMPLE_M)
        for i in np.flatnonzero((m == man.code) & (np.r_[-1, m[:-1]] != man.code)):
            if i + k < len(m) and np.all(m[i:i + k + 1] == man.code):
                return int(i + k)
        return None
    return pick


def far_road_centre(img: np.ndarray, app: Appearance) -> float:
    """Mean over the rows of the lower half's far band of the road pixels' mean column."""
    mask = road_mask(img, app)[FAR_BAND]
    rows = [np.flatnonzero(r).mean() for r in mask if r.sum() > 10]
    assert len(rows) > 20, "too little road visible"
    return float(np.mean(rows))


def pose(route: Route, i: int) -> tuple[float, float, float]:
    return float(route.x[i]), float(route.y[i]), float(route.heading[i])


def test_curves_bend_the_road_to_their_side(cam: Camera, town01: Town) -> None:
    app = cam.appearance
    left = cam.render(*pose(*first_pose(town01, into_maneuver(Maneuver.TURN_LEFT, 6.0))))
    right = cam.render(*pose(*first_pose(town01, into_maneuver(Maneuver.TURN_RIGHT, 6.0))))
    straight = cam.render(*pose(*first_pose(town01, into_maneuver(Maneuver.GO_STRAIGHT, 30.0))))
    c = W / 2
    # In the right-hand lane the road's centre is a little left of the car even when straight.
    assert abs(far_road_centre(straight, app) - c) < 45
    assert far_road_centre(left, app) < c - 60
    assert far_road_centre(right, app) > c + 40
    # Near the car the asphalt is under the camera in every case.
    for img in (left, right, straight):
        assert road_mask(img, app)[H - 40:, W // 2 - 40:W // 2 + 40].mean() > 0.9


def stem_approach(town: Town, ahead_m: float = 5.0):
    """A point `ahead_m` before a T-junction entered along its stem (no arm straight on)."""
    def pick(route: Route) -> int | None:
        for i in np.flatnonzero(np.abs(route.junction_ahead_m - ahead_m) < SAMPLE_M / 2):
            j = i + np.argmax(route.in_junction[i:])
            junction = town.junction_by_id[route.element_at(int(j))]
            h = route.heading[i]
            ahead = [a for a in junction.arms
                     if a.direction[0] * math.cos(h) + a.direction[1] * math.sin(h) > 0.9]
            if not ahead and not route.in_junction[i]:
                return int(i)
        return None
    return pick


def test_t_junction_approach_shows_the_crossing_road(cam: Camera, town01: Town) -> None:
    route, i = first_pose(town01, stem_approach(town01))
    j = i + int(np.argmax(route.in_junction[i:]))
    centre = town01.junction_by_id[route.element_at(j)].center
    dist = math.hypot(centre[0] - route.x[i], centre[1] - route.y[i])
    row = int(round(HORIZON + cam.mount_height_m * (W / 2) / dist))  # focal length W/2 px
    mask = road_mask(cam.render(*pose(route, i)), cam.appearance)[row - 2:row + 3]
    cols = np.flatnonzero(mask.any(axis=0))
    assert mask.mean() > 0.75
    assert cols.min() < 0.05 * W and cols.max() > 0.95 * W
    # Mid-block, the same distance ahead shows only the road itself.
    straight = cam.render(*pose(*first_pose(town01, into_maneuver(Maneuver.GO_STRAIGHT, 30.0))))
    assert road_mask(straight, cam.appearance)[row - 2:row + 3].mean() < 0.45


def test_mirrored_town_renders_the_mirrored_frame(town01: Town) -> None:
    app = Appearance.preset("evening")
    route, i = first_pose(town01, into_maneuver(Maneuver.TURN_RIGHT_AT_JUNCTION, 3.0))
    x, y, yaw = pose(route, i)
    with Camera(town01, W, H, appearance=app) as a, \
            Camera(town01.mirrored(), W, H, appearance=app.mirrored()) as b:
        for dx in (0.0, -25.0):  # in the junction, and before it
            px, py = x + dx * math.cos(yaw), y + dx * math.sin(yaw)
            f = a.render(px, py, yaw).astype(int)
            g = b.render(-px, py, math.pi - yaw).astype(int)
            # Measured 0.05-0.2 (rasterisation ties); unmirrored surface noise alone gives ~1.
            assert np.abs(f[:, ::-1] - g).mean() < 0.5
            assert np.abs(f - g).mean() > 5  # the view is not symmetric by itself


def test_frames_are_reproducible_by_seed() -> None:
    town = Town.named("town02")
    route = Route.random(town, np.random.default_rng(1))
    p = route_pose(route, 40.0)
    with Camera(town, 320, 240, seed=3) as a, Camera(town, 320, 240, seed=3) as b, \
            Camera(town, 320, 240, seed=4) as c:
        fa = a.render(*p)
        np.testing.assert_array_equal(fa, a.render(*p))
        np.testing.assert_array_equal(fa, b.render(*p))
        assert np.abs(fa.astype(int) - c.render(*p)).mean() > 0.5  # the seed changes the look
    # Cameras share a cached mesh; building it again gives the same mesh.
    one, two = (build_scene(town, Appearance.preset("noon"), 3) for _ in range(2))
    np.testing.assert_array_equal(one.vertices, two.vertices)
    np.testing.assert_array_equal(one.indices, two.indices)


def test_frame_shape_and_dtype_for_a_custom_size() -> None:
    img = render_route_frame("town02", seed=2, at_m=30.0, width=200, height=150,
                             appearance="overcast")
    assert img.shape == (150, 200, 3) and img.dtype == np.uint8
    assert img.flags.writeable and img.flags.c_contiguous
    assert img.std() > 10  # a picture, not a blank frame


def test_route_frame_outside_the_route_is_refused() -> None:
    with pytest.raises(ValueError, match="outside the route"):
        render_route_frame("town02", seed=2, at_m=1e6, width=64, height=48)


def test_appearance_presets_random_and_mirror() -> None:
    noon = Appearance.preset("noon")
    assert Appearance.random(5) == Appearance.random(5)
    assert Appearance.random(5) != Appearance.random(6)
    assert noon.mirrored().mirrored() == noon
    sx, sy, sz = noon.sun_direction
    mx, my, mz = noon.mirrored().sun_direction
    assert (mx, my, mz) == pytest.approx((-sx, sy, sz))
    with pytest.raises(ValueError, match="unknown appearance preset"):
        Appearance.preset("midnight")


def test_random_appearances_render_differently() -> None:
    town = Town.named("town02")
    p = route_pose(Route.random(town, np.random.default_rng(0)), 20.0)
    frames = []
    for seed in (1, 2):
        with Camera(town, 160, 120, appearance=Appearance.random(seed)) as c:
            frames.append(c.render(*p).astype(int))
    assert np.abs(frames[0] - frames[1]).mean() > 5


def test_benchmark_reports_frames_per_second() -> None:
    out = benchmark_fps("town02", width=160, height=120, frames=20, runs=2)
    assert out["width"] == 160 and out["height"] == 120 and len(out["runs"]) == 2
    assert out["fps"] > 0 and out["triangles_drawn"] < out["triangles"]


def test_nearest_visible_ground():
    from whydrive.sensors.camera import nearest_ground_m

    # 90 degrees across a 4:3 frame: the bottom row looks down atan(0.75); 1.5 m / 0.75.
    assert nearest_ground_m() == pytest.approx(2.0)
    assert nearest_ground_m(pitch_deg=-10.0) < 2.0
    assert nearest_ground_m(pitch_deg=40.0) == math.inf


def _yellow(img: np.ndarray) -> np.ndarray:
    """Pixels of a yellow road line: red and green well above blue."""
    f = img.astype(int)
    return (f[..., 0] > 120) & (f[..., 1] > 90) & (f[..., 0] - f[..., 2] > 70)


def test_carla_like_look_what_a_viewer_sees(town01: Town) -> None:
    # CARLA's towns (the paper's frames): light concrete, a yellow dashed centre line, no
    # edge lines, a camera lower and pitched down to the road.
    carla = Appearance.preset("carla-like")
    noon = Appearance.preset("noon")
    p = pose(*first_pose(town01, into_maneuver(Maneuver.GO_STRAIGHT, 30.0)))
    frames = {}
    for name, app in {"carla": carla, "noon": noon,
                      "sunlit": dataclasses.replace(carla, shadows=False),
                      "edges": dataclasses.replace(carla, edge_lines=True),
                      "level": dataclasses.replace(carla, camera_pitch_deg=0.0)}.items():
        with Camera(town01, W, H, appearance=app) as c:
            frames[name] = c.render(*p)
            if name == "carla":
                assert c.pitch == pytest.approx(math.radians(-12.0))
                assert c.mount_height_m == 1.3
    low = slice(H // 2, H)
    # The centre line is yellow, and only in this look.
    assert _yellow(frames["carla"][low]).sum() > 200
    assert _yellow(frames["noon"][low]).sum() == 0
    # The asphalt under the car is much lighter than noon's (in the sun: here a building's
    # shadow lies across it).
    patch = (slice(H - 30, H), slice(W // 2 - 20, W // 2 + 20))
    assert frames["sunlit"][patch].mean() > 1.4 * frames["noon"][patch].mean()
    assert frames["carla"][patch].mean() < 0.8 * frames["sunlit"][patch].mean()
    # Edge lines: turned on, bright lines appear near both curbs and nothing else changes
    # much; off (the look), none.
    diff = frames["edges"].astype(int).sum(axis=2) - frames["carla"].astype(int).sum(axis=2)
    brighter = diff > 60
    assert brighter[:, : W // 2].sum() > 300 and brighter[:, W // 2:].sum() > 300
    assert (diff < -60).sum() < 0.1 * brighter.sum()
    # Pitched 12 degrees down, the far end of the centre line (near the horizon) sits
    # f tan(12 deg) = 68 px higher in the frame than with a level camera.
    top = {k: int(np.flatnonzero(_yellow(frames[k]).any(axis=1))[0]) for k in ("carla", "level")}
    assert 45 < top["level"] - top["carla"] < 90, top


def test_wide_looks_span_carla_and_keep_random_as_it_was() -> None:
    looks = [Appearance.wide(seed) for seed in range(60)]
    assert Appearance.wide(7) == Appearance.wide(7) and looks[0] != looks[1]
    # On top of random's own draws, which stay as they were (recorded drives depend on them).
    drawn = {"name", "road_color", "centre_line_color", "edge_lines", "camera_height_m",
             "camera_pitch_deg", "camera_fov_deg", "sky_zenith", "sky_horizon", "haze_density",
             "shadows", "render_size", "jpeg_quality", "motion_blur", "guard_rails"}
    for seed, look in enumerate(looks[:10]):
        base = Appearance.random(seed)
        for f in dataclasses.fields(Appearance):
            if f.name not in drawn:
                assert getattr(look, f.name) == getattr(base, f.name), f.name
    yellow = [lk.centre_line[0] - lk.centre_line[2] > 0.3 for lk in looks]
    assert 10 < sum(yellow) < 50
    assert 10 < sum(lk.edge_lines for lk in looks) < 50
    road = [lk.road_color[0] for lk in looks]
    assert min(road) < 0.3 and max(road) > 0.55  # dark asphalt to CARLA's light concrete
    for name, low, high in (("camera_height_m", 1.2, 2.4), ("camera_pitch_deg", -12.0, 2.0),
                            ("camera_fov_deg", 70.0, 110.0)):
        v = [getattr(lk, name) for lk in looks]
        span = high - low
        assert low <= min(v) < low + 0.2 * span and high - 0.2 * span < max(v) <= high, name


def test_guard_rails_line_the_bends(town01: Town) -> None:
    carla = Appearance.preset("carla-like")
    assert carla.guard_rails and not Appearance.preset("noon").guard_rails
    bare = dataclasses.replace(carla, guard_rails=False, shadows=False)
    railed = dataclasses.replace(bare, guard_rails=True)
    assert build_scene(town01, railed).n_triangles > build_scene(town01, bare).n_triangles
    # In a bend the rail stands beside the road: a band of changed pixels at the road's
    # side, below the horizon; on a straight nothing changes.
    bend = pose(*first_pose(town01, into_maneuver(Maneuver.TURN_LEFT, 6.0)))
    straight = pose(*first_pose(town01, into_maneuver(Maneuver.GO_STRAIGHT, 30.0)))
    for p, changed in ((bend, True), (straight, False)):
        frames = []
        for app in (bare, railed):
            with Camera(town01, W, H, appearance=app) as c:
                frames.append(c.render(*p).astype(int))
        diff = np.abs(frames[1] - frames[0]).sum(axis=2) > 30
        if changed:
            assert diff.sum() > 0.005 * diff.size and diff[: H // 3].sum() < 0.1 * diff.sum()
        else:
            assert diff.sum() < 0.002 * diff.size
