"""Sun shadows: the static town's baked into its mesh, the actors' drawn per frame."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from whydrive.sensors.actor_shadows import shade_factor, shadow_polygons
from whydrive.sensors.appearance import Appearance
from whydrive.sensors.mesh import PRIO_PROP, PRIO_ROAD, MeshBuilder, boxes, sun_light
from whydrive.sensors.shadows import DECAL_LIFT_M, shadow_copies


def _sun(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _ground_and_box(height: float = 3.0) -> MeshBuilder:
    b = MeshBuilder()
    quad = np.array([[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], float)
    b.add(quad, (0, 0, 1), (0.5, 0.5, 0.5), [[0, 1, 2], [0, 2, 3]], PRIO_ROAD)
    boxes(b, np.array([0.0]), np.array([0.0]), np.array([0.0]), np.array([2.0]),
          np.array([2.0]), 0.0, height, (0.6, 0.4, 0.3))
    return b


def _areas(pos: np.ndarray) -> np.ndarray:
    t = pos.reshape(-1, 3, 3)
    return 0.5 * np.abs(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])[:, 2])


def test_a_box_casts_its_swept_footprint_onto_the_ground() -> None:
    p, nrm, albedo, emit, tris, key = _ground_and_box()._wound()
    ground = key % 8 == PRIO_ROAD
    # Sun in the east, 45 degrees up: a 3 m box's shadow reaches 3 m west of it.
    pos, src, w = shadow_copies(p, tris, ground, key % 8 == PRIO_PROP, _sun(0.0, 45.0))
    assert _areas(pos).sum() == pytest.approx(2.0 * (2.0 + 3.0), abs=0.05)
    assert pos[:, 0].min() == pytest.approx(-4.0, abs=0.02)
    assert pos[:, 0].max() == pytest.approx(1.0, abs=0.02)
    assert np.abs(pos[:, 1]).max() == pytest.approx(1.0, abs=0.02)
    assert np.allclose(pos[:, 2], DECAL_LIFT_M)
    assert ground[src].all() and np.allclose(w.sum(1), 1.0)
    # Lower sun, longer shadow: tan(20 deg) = h / L.
    pos, _, _ = shadow_copies(p, tris, ground, key % 8 == PRIO_PROP, _sun(0.0, 20.0))
    assert pos[:, 0].min() == pytest.approx(-1.0 - 3.0 / math.tan(math.radians(20.0)), abs=0.05)
    # The sun below the horizon: no shadows at all.
    pos, _, _ = shadow_copies(p, tris, ground, key % 8 == PRIO_PROP, _sun(0.0, 1.0))
    assert len(pos) == 0


def test_shadowed_ground_keeps_its_albedo_and_loses_the_sun() -> None:
    app = dataclasses.replace(Appearance.preset("noon"), sun_azimuth_deg=0.0,
                              sun_elevation_deg=45.0, shadows=True)
    plain = _ground_and_box().build(dataclasses.replace(app, shadows=False))
    mesh = _ground_and_box().build(app)
    v = mesh.vertices
    added = v[len(plain.vertices):]
    assert len(added) > 0 and mesh.n_triangles > plain.n_triangles
    up = np.array([[0.0, 0.0, 1.0]])
    lit = 0.5 * sun_light(app, up)[0]
    shaded = 0.5 * sun_light(app, up, direct=False)[0]
    assert np.allclose(added[:, 3:], shaded, atol=1e-5)
    assert (shaded < lit).all()
    # The ratio the actors' shadows multiply by is the same.
    assert np.allclose(shaded / lit, shade_factor(app), atol=1e-5)
    # Each copy sits inside the town mesh's triangle list, drawn with the ground.
    used = np.unique(mesh.indices)
    assert used.max() == len(v) - 1


def test_actor_shadow_is_the_footprint_swept_along_the_sun() -> None:
    sun = _sun(0.0, 45.0)
    length, width, height = 4.0, 2.0, 1.5
    for yaw in (0.0, 0.4, math.pi / 2, 2.5):
        tris = shadow_polygons(np.array([10.0]), np.array([5.0]), np.array([0.15]),
                               np.array([yaw]), np.array([length]), np.array([width]),
                               np.array([height]), sun)[0]
        a = 0.5 * np.abs(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, 2])
        sweep = 0.85 * height  # along -x, at 45 degrees
        # Footprint plus the band it sweeps: its extent across the sweep times its length.
        across = abs(length * math.sin(yaw)) + abs(width * math.cos(yaw))
        assert a.sum() == pytest.approx(length * width + sweep * across, rel=1e-6), yaw
        assert np.allclose(tris[..., 2], 0.15 + 0.02)
        xs = tris[..., 0]
        half_x = abs(length * math.cos(yaw)) / 2 + abs(width * math.sin(yaw)) / 2
        assert xs.min() == pytest.approx(10.0 - half_x - sweep)
        assert xs.max() == pytest.approx(10.0 + half_x)


def test_shadows_only_darken_the_frame(town01) -> None:
    from whydrive.sensors.camera import route_capture

    carla = Appearance.preset("carla-like")
    assert carla.shadows and not Appearance.preset("noon").shadows
    on = route_capture(town01, 5, 80.0, 320, 240, carla, "busy").image.astype(int)
    off = route_capture(town01, 5, 80.0, 320, 240, dataclasses.replace(carla, shadows=False),
                        "busy").image.astype(int)
    diff = on.sum(axis=2) - off.sum(axis=2)
    darker, brighter = (diff < -30).sum(), (diff > 30).sum()
    assert darker > 0.01 * diff.size, darker
    assert brighter < 0.05 * darker, (darker, brighter)
