"""How the town looks to the camera: time of day, sky, haze, surface colours, scenery.

The geometry of a town is fixed by `whydrive.world`; everything that only changes how it
looks lives here, in one frozen `Appearance`, so that a data set can randomise the look
(`Appearance.random`) without touching what the car drives on, and so that a named preset
(`Appearance.preset`) reproduces a frame exactly.

Colours are display RGB in [0, 1]. Light colours may exceed 1 (they multiply albedos).
Directions follow the world: x east, y north, z up; the sun azimuth is counter-clockwise
from +x, like every heading in whydrive.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass, replace

import numpy as np

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Appearance:
    """Everything about a frame's look that is not geometry.

    `mirror_x` marks the look of a town reflected x -> -x: the sun's azimuth is mirrored and
    the surface noise and the scenery's placement are flipped, so that the mirrored town
    renders as the mirrored frame.
    """

    name: str = "noon"
    # -- sun and sky light
    sun_azimuth_deg: float = -120.0
    sun_elevation_deg: float = 60.0
    sun_color: RGB = (0.86, 0.82, 0.74)
    """Direct sunlight reaching a surface facing the sun."""
    sky_light: RGB = (0.44, 0.48, 0.56)
    """Ambient light from the sky hemisphere (lights surfaces facing up)."""
    ground_light: RGB = (0.24, 0.23, 0.20)
    """Light bounced off the ground (lights surfaces facing down)."""
    # -- sky and haze
    sky_zenith: RGB = (0.24, 0.45, 0.80)
    sky_horizon: RGB = (0.70, 0.79, 0.90)
    """The colour of the haze that distant geometry fades into, and of the sky's horizon."""
    sun_glow: RGB = (0.25, 0.22, 0.15)
    """Added to haze and sky towards the sun."""
    sun_disc: RGB = (1.0, 0.98, 0.92)
    haze_density: float = 0.0035
    """Exponential fog coefficient (1/m); geometry also fades out completely by the far plane."""
    cloud_cover: float = 0.25
    cloud_color: RGB = (0.95, 0.96, 0.98)
    # -- surfaces
    road_color: RGB = (0.30, 0.30, 0.31)
    marking_color: RGB = (0.82, 0.82, 0.78)
    centre_line_color: RGB | None = None
    """The road's centre line (dashed, solid near junctions); None: `marking_color`."""
    edge_lines: bool = True
    """Solid lines along both curbs (CARLA's towns have none)."""
    sidewalk_color: RGB = (0.56, 0.55, 0.52)
    curb_color: RGB = (0.66, 0.65, 0.62)
    grass_color: RGB = (0.26, 0.40, 0.15)
    building_colors: tuple[RGB, ...] = (
        (0.62, 0.36, 0.27), (0.72, 0.64, 0.52), (0.80, 0.76, 0.66), (0.55, 0.45, 0.38),
        (0.68, 0.52, 0.36), (0.74, 0.70, 0.72), (0.50, 0.56, 0.62), (0.84, 0.80, 0.70),
    )
    roof_colors: tuple[RGB, ...] = ((0.28, 0.26, 0.25), (0.40, 0.24, 0.20), (0.34, 0.34, 0.36))
    foliage_color: RGB = (0.20, 0.36, 0.12)
    trunk_color: RGB = (0.32, 0.24, 0.17)
    metal_color: RGB = (0.42, 0.43, 0.45)
    fence_color: RGB = (0.48, 0.36, 0.24)
    texture_noise: float = 1.0
    """Strength of the surface texture, vertex-colour noise (asphalt patches, grass patches,
    mottled concrete, leaves); 0 is flat colour."""
    color_jitter: float = 0.06
    """Per-object colour variation (trees, buildings), as a fraction of the colour."""
    prop_density: float = 1.0
    """Density of extra scenery (trees and bushes in the blocks and a tree line around the
    town). The town's own props are always drawn: the env collides the car against them."""
    guard_rails: bool = False
    """Steel guard rails along the bends (CARLA's towns have them)."""
    rail_color: RGB = (0.66, 0.68, 0.70)
    shadows: bool = False
    """The props' sun shadows on the ground (`whydrive.sensors.shadows`) and the actors'
    (`whydrive.sensors.actors`). Off by default: the looks the committed models were
    trained on had none."""
    mirror_x: bool = False
    # -- the camera's mount, where a look fixes it (None: the Camera's own arguments)
    camera_height_m: float | None = None
    camera_pitch_deg: float | None = None
    """Up positive: a camera pitched down to the road reads as negative."""
    camera_fov_deg: float | None = None
    # -- what the sensor and its storage do to a frame (`whydrive.sensors.degrade`; the
    # recorder applies them, the camera itself draws the scene as it is)
    render_size: tuple[int, int] | None = None
    """(width, height) the camera renders at before the frame is resampled to the drive's
    size (CARLA's 1038x780 frames); None: the drive's size."""
    jpeg_quality: int | None = None
    """The frame passes through a JPEG of this quality (CARLA's compressed frames)."""
    motion_blur: float = 0.0
    """Weight of the frame seen from the previous tick's pose blended into each frame."""

    def __post_init__(self) -> None:
        if not -10.0 <= self.sun_elevation_deg <= 90.0:
            raise ValueError(f"appearance {self.name!r}: sun_elevation_deg "
                             f"{self.sun_elevation_deg} is outside [-10, 90]")
        for field in ("haze_density", "prop_density", "texture_noise", "color_jitter"):
            if getattr(self, field) < 0:
                raise ValueError(f"appearance {self.name!r}: {field} must not be negative")
        if not 0.0 <= self.cloud_cover <= 1.0:
            raise ValueError(f"appearance {self.name!r}: cloud_cover must be within [0, 1]")
        if not self.building_colors or not self.roof_colors:
            raise ValueError(f"appearance {self.name!r}: needs building and roof colours")
        for field, low, high in (("camera_height_m", 0.3, 5.0), ("camera_pitch_deg", -45.0, 45.0),
                                 ("camera_fov_deg", 1.0, 170.0)):
            v = getattr(self, field)
            if v is not None and not low <= v <= high:
                raise ValueError(f"appearance {self.name!r}: {field} {v} is outside "
                                 f"[{low}, {high}]")
        if self.render_size is not None and (
                len(self.render_size) != 2 or not all(16 <= int(v) <= 4096
                                                      for v in self.render_size)):
            raise ValueError(f"appearance {self.name!r}: render_size {self.render_size!r} "
                             f"must be (width, height), each 16 to 4096 pixels")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"appearance {self.name!r}: jpeg_quality {self.jpeg_quality} is "
                             f"outside [1, 100]")
        if not 0.0 <= self.motion_blur <= 0.5:
            raise ValueError(f"appearance {self.name!r}: motion_blur {self.motion_blur} is "
                             f"outside [0, 0.5]")

    @property
    def centre_line(self) -> RGB:
        """The centre line's colour."""
        return self.marking_color if self.centre_line_color is None else self.centre_line_color

    # ---- derived ------------------------------------------------------------------------

    @property
    def sun_direction(self) -> tuple[float, float, float]:
        """Unit vector towards the sun (world frame)."""
        az, el = math.radians(self.sun_azimuth_deg), math.radians(self.sun_elevation_deg)
        return (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))

    def mirrored(self) -> Appearance:
        """The look of the mirrored town (x -> -x): sun azimuth a -> 180 - a, noise flipped."""
        return replace(self, sun_azimuth_deg=_wrap_deg(180.0 - self.sun_azimuth_deg),
                       mirror_x=not self.mirror_x)

    # ---- construction -------------------------------------------------------------------

    @classmethod
    def preset(cls, name: str) -> Appearance:
        """A named fixed look, for reproducible frames: one of `PRESETS`."""
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown appearance preset {name!r}; expected one of "
                             f"{', '.join(PRESETS)}") from None

    @classmethod
    def random(cls, seed: int) -> Appearance:
        """A random look: time of day, weather, haze, every surface colour, scenery density.

        Same seed, same look. Colours stay plausible (grass is green, asphalt grey) so that a
        VQA model learns invariance to the look rather than to an impossible world.
        """
        rng = np.random.default_rng(seed)
        elevation = float(rng.uniform(4.0, 72.0))
        azimuth = float(rng.uniform(-180.0, 180.0))
        overcast = float(rng.uniform(0.0, 1.0)) ** 2 if rng.uniform() < 0.3 else 0.0
        light = sky_lighting(elevation, overcast, haze=float(rng.uniform(0.6, 1.8)))
        light["cloud_cover"] = max(light["cloud_cover"], float(rng.uniform(0.0, 0.55)))
        for key in ("sky_zenith", "sky_horizon"):
            light[key] = _jitter(light[key], rng, 0.02, 0.15, 0.05)

        def jit(c: RGB, hue: float = 0.02, sat: float = 0.15, val: float = 0.12) -> RGB:
            return _jitter(c, rng, hue, sat, val)

        base = PRESETS["noon"]
        return cls(
            name=f"random-{seed}",
            sun_azimuth_deg=azimuth,
            sun_elevation_deg=elevation,
            **light,
            road_color=jit(base.road_color, 0.05, 0.5, 0.25),
            marking_color=jit(base.marking_color, 0.03, 0.3, 0.08),
            sidewalk_color=jit(base.sidewalk_color, 0.05, 0.4, 0.15),
            curb_color=jit(base.curb_color, 0.05, 0.3, 0.1),
            grass_color=jit(base.grass_color, 0.05, 0.25, 0.25),
            building_colors=tuple(jit(c, 0.04, 0.25, 0.15) for c in base.building_colors),
            roof_colors=tuple(jit(c, 0.04, 0.3, 0.2) for c in base.roof_colors),
            foliage_color=jit(base.foliage_color, 0.05, 0.25, 0.25),
            trunk_color=jit(base.trunk_color),
            metal_color=jit(base.metal_color, 0.02, 0.2, 0.15),
            fence_color=jit(base.fence_color, 0.04, 0.3, 0.2),
            texture_noise=float(rng.uniform(0.4, 1.6)),
            color_jitter=float(rng.uniform(0.02, 0.12)),
            prop_density=float(rng.uniform(0.3, 1.6)),
        )

    @classmethod
    def wide(cls, seed: int) -> Appearance:
        """`random(seed)`'s look spread wider, over CARLA's towns and beyond: asphalt from
        dark to light concrete, the centre line yellow or white, edge lines or none, a pale
        hazy sky now and then, shadows three times in four, the camera's mount drawn too
        (1.2-2.4 m up, pitched -12 to +2 degrees, 70-110 degrees of field of view), and what
        the sensor does: rendered at 1038x780 half the time, a JPEG of quality 30-95 six
        times in ten, motion blur three in ten; guard rails in the bends half the time.
        Same seed, same look; `random`'s own draws are untouched (this one draws from its
        own stream on top)."""
        base = cls.random(seed)
        rng = np.random.default_rng([seed, 18])
        road = (float(rng.uniform(0.22, 0.36)) if rng.uniform() < 0.5
                else float(rng.uniform(0.42, 0.64)))
        road_color = _jitter((road, road, road * 0.97), rng, 0.05, 0.5, 0.05)
        yellow = rng.uniform() < 0.5
        centre = (_jitter((0.82, 0.66, 0.18), rng, 0.02, 0.15, 0.12) if yellow
                  else base.marking_color)
        extra: dict = {}
        if rng.uniform() < 0.35:
            # Pale, hazy daylight (CARLA's): the sky washed towards grey-white.
            pale = float(rng.uniform(0.4, 0.9))
            grey = np.array([0.86, 0.87, 0.88])
            extra = {"sky_zenith": _rgb(np.asarray(base.sky_zenith) * (1 - pale) + grey * pale),
                     "sky_horizon": _rgb(np.asarray(base.sky_horizon) * (1 - pale)
                                         + grey * pale),
                     "haze_density": base.haze_density * float(rng.uniform(1.0, 2.5))}
        return replace(base, name=f"wide-{seed}", road_color=road_color,
                       centre_line_color=centre, edge_lines=bool(rng.uniform() < 0.5),
                       camera_height_m=round(float(rng.uniform(1.2, 2.4)), 3),
                       camera_pitch_deg=round(float(rng.uniform(-12.0, 2.0)), 2),
                       camera_fov_deg=round(float(rng.uniform(70.0, 110.0)), 1),
                       shadows=bool(rng.uniform() < 0.75),
                       render_size=(1038, 780) if rng.uniform() < 0.5 else None,
                       jpeg_quality=int(rng.integers(30, 96)) if rng.uniform() < 0.6 else None,
                       motion_blur=round(float(rng.uniform(0.15, 0.45)), 3)
                       if rng.uniform() < 0.3 else 0.0,
                       guard_rails=bool(rng.uniform() < 0.5), **extra)


_EXPOSURE_TARGET = 0.95


def sky_lighting(elevation_deg: float, overcast: float = 0.0, haze: float = 1.0) -> dict:
    """Sun, sky and haze colours for a sun `elevation_deg` above the horizon.

    A low sun is dimmer and redder (longer path through the air) and tints the haze; an
    overcast sky (0..1) moves light from the sun into a grey, brighter ambient.
    """
    e = max(elevation_deg, 0.5)
    low = math.exp(-e / 12.0)  # 1 at the horizon, ~0 high up
    # Direct sun: dimmer and warmer when low, mostly gone under cloud.
    warm = np.array([1.0, 0.86 - 0.3 * low, 0.72 - 0.5 * low])
    sun = warm * (0.95 - 0.35 * low) * (1.0 - 0.85 * overcast)
    sky_light = np.array([0.40, 0.45, 0.56]) * (0.75 + 0.3 * min(e, 60) / 60)
    sky_light = sky_light * (1 - low * 0.35) + np.array([0.16, 0.08, 0.0]) * low
    grey = np.array([0.62, 0.63, 0.66])
    sky_light = sky_light * (1 - overcast) + grey * overcast
    ground_light = 0.5 * sky_light * np.array([0.95, 0.92, 0.82])
    zenith = np.array([0.22, 0.42, 0.78]) * (0.8 + 0.2 * min(e, 45) / 45)
    zenith = zenith * (1 - 0.4 * low) + np.array([0.1, 0.05, 0.1]) * low
    horizon = np.array([0.72, 0.80, 0.90]) * (1 - 0.5 * low) + np.array([0.92, 0.66, 0.46]) * (
        0.5 * low)
    glow = np.array([0.30, 0.22, 0.10]) * (0.4 + 0.9 * low)
    zenith = zenith * (1 - overcast) + grey * 0.95 * overcast
    horizon = horizon * (1 - overcast) + grey * 1.08 * overcast
    glow = glow * (1 - overcast)
    disc = np.array([1.0, 0.97, 0.88]) * (1 - 0.2 * low) + np.array([0.0, -0.15, -0.35]) * low
    # Exposure: like a camera, brighten a dim scene until the road gets the light of a
    # clear day's grey morning, so a low sun makes long warm light, not a black frame.
    horizontal = float((sun * math.sin(math.radians(e)) + sky_light).mean())
    exposure = min(2.5, max(1.0, _EXPOSURE_TARGET / horizontal))
    sun, sky_light, ground_light = sun * exposure, sky_light * exposure, ground_light * exposure
    sun = sun * min(1.0, 1.25 / sun.max())  # walls facing a low sun glow, but keep detail
    return {
        "sun_color": _rgb(sun),
        "sky_light": _rgb(sky_light),
        "ground_light": _rgb(ground_light),
        "sky_zenith": _rgb(zenith),
        "sky_horizon": _rgb(horizon),
        "sun_glow": _rgb(glow),
        "sun_disc": _rgb(disc * (1 - 0.9 * overcast) + grey * 0.9 * overcast),
        "haze_density": float(0.0035 * haze * (1 + 1.5 * overcast)),
        "cloud_cover": float(min(1.0, 0.25 + 0.75 * overcast)),
        "cloud_color": _rgb(np.array([0.97, 0.97, 0.98]) * (1 - 0.3 * low)
                            + np.array([0.25, 0.1, 0.0]) * low * 0.8),
    }


def _rgb(v: np.ndarray) -> RGB:
    v = np.clip(np.asarray(v, dtype=float), 0.0, 4.0)
    return (round(float(v[0]), 4), round(float(v[1]), 4), round(float(v[2]), 4))


def _jitter(c: RGB, rng: np.random.Generator, hue: float, sat: float, val: float) -> RGB:
    h, s, v = colorsys.rgb_to_hsv(*c)
    h = (h + rng.uniform(-hue, hue)) % 1.0
    s = min(1.0, max(0.0, s * (1 + rng.uniform(-sat, sat))))
    v = min(1.0, max(0.02, v * (1 + rng.uniform(-val, val))))
    return _rgb(np.array(colorsys.hsv_to_rgb(h, s, v)))


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _make_presets() -> dict[str, Appearance]:
    noon = Appearance()
    morning = replace(noon, name="morning", sun_azimuth_deg=-20.0, sun_elevation_deg=22.0,
                      **sky_lighting(22.0, haze=1.3))
    evening = replace(noon, name="evening", sun_azimuth_deg=160.0, sun_elevation_deg=7.0,
                      **sky_lighting(7.0, haze=1.2))
    overcast = replace(noon, name="overcast", sun_azimuth_deg=-100.0, sun_elevation_deg=45.0,
                       **sky_lighting(45.0, overcast=1.0, haze=1.2),
                       grass_color=(0.24, 0.36, 0.15), road_color=(0.27, 0.27, 0.28))
    foggy = replace(overcast, name="foggy", haze_density=0.02,
                    sky_horizon=(0.70, 0.71, 0.72), sky_zenith=(0.64, 0.65, 0.67))
    # The look of CARLA's towns in the paper's frames (../shared/datasets/vqa-ad): light
    # grey concrete, a yellow dashed centre line and no edge lines, a high sun casting
    # long shadows, paler haze; the camera lower than whydrive's and pitched down to the
    # road (the road's vanishing point sits near the middle of CARLA's frames).
    pale_sky = {**sky_lighting(40.0, haze=1.1), "sky_zenith": (0.62, 0.70, 0.80),
                "sky_horizon": (0.84, 0.86, 0.87), "haze_density": 0.006}
    carla = replace(noon, name="carla-like", sun_azimuth_deg=-135.0, sun_elevation_deg=40.0,
                    **pale_sky, road_color=(0.58, 0.58, 0.56), marking_color=(0.86, 0.86, 0.84),
                    centre_line_color=(0.80, 0.64, 0.16), edge_lines=False,
                    sidewalk_color=(0.60, 0.59, 0.56), curb_color=(0.66, 0.65, 0.62),
                    texture_noise=0.6, camera_height_m=1.3, camera_pitch_deg=-12.0,
                    shadows=True, guard_rails=True)
    return {p.name: p for p in (noon, morning, evening, overcast, foggy, carla)}


PRESETS: dict[str, Appearance] = _make_presets()
"""The fixed looks: noon, morning, evening, overcast, foggy, carla-like."""
