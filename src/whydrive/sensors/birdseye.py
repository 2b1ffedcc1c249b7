"""The bird's-eye view for humans: a town map with a route coloured by maneuver, and the
top-down map around the car (the dashboard's mini-map), both with the traffic when given
(cars and parked cars in their colours, pedestrians, zebra crossings, and each light as a
dot in its state at its stop line).

The whole-town picture is drawn once with matplotlib; the map around the car crops that
raster (PIL) and draws the traffic of the frame onto the crop, so it costs about a
millisecond a frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as PolygonPatch
from PIL import Image, ImageDraw

from whydrive.sensors.actor_shapes import CAR_PAINT, SHIRTS
from whydrive.world.geometry import sample_piece
from whydrive.world.maneuver import MANEUVERS, Maneuver
from whydrive.world.route import Route
from whydrive.world.sumo_net import Crossing
from whydrive.world.town import Town
from whydrive.world.traffic.actors import PEDESTRIAN, Actors
from whydrive.world.traffic.lights import Light

MANEUVER_COLOURS = {
    Maneuver.GO_STRAIGHT: "#2b83ba",
    Maneuver.TURN_LEFT: "#1a9641",
    Maneuver.TURN_RIGHT: "#fdae61",
    Maneuver.TURN_LEFT_AT_JUNCTION: "#7b3294",
    Maneuver.TURN_RIGHT_AT_JUNCTION: "#d7191c",
}
PROP_COLOURS = {"building": "#b9a48f", "tree": "#3a7d2c", "pole": "#444444",
                "fence": "#8c6d46", "traffic_light": "#e0b000", "speed_sign": "#d03030"}
ROAD = "#5a5a5a"
SIDEWALK = "#c8c8c0"
GRASS = "#a9c98f"
LIGHT_COLOURS = {"G": (30, 200, 60), "y": (250, 190, 0), "r": (230, 30, 30)}
ZEBRA = (235, 235, 230)
PEDESTRIAN_RADIUS_M = 0.45
"""Drawn larger than a person (0.5 m across) so that one shows on a map at 2 px a metre."""


def _band(piece, half_width: float) -> np.ndarray:
    left = sample_piece(piece, 1.0, half_width)
    right = sample_piece(piece, 1.0, -half_width)
    return np.vstack([left, right[::-1]])


def _prop_polygon(p) -> np.ndarray:
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    hl, hw = p.length / 2, p.width / 2
    return np.array([[p.x + c * a - s * b, p.y + s * a + c * b]
                     for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))])


def _box_corners(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray,
                 width: np.ndarray) -> np.ndarray:
    """Corners (n, 4, 2) of oriented rectangles."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    a = np.array([1.0, 1.0, -1.0, -1.0])[None] * length[:, None] / 2
    b = np.array([1.0, -1.0, -1.0, 1.0])[None] * width[:, None] / 2
    return np.stack([x[:, None] + c * a - s * b, y[:, None] + s * a + c * b], -1)


def _zebra_stripes(c: Crossing) -> list[np.ndarray]:
    """The stripes (4, 2) of a zebra crossing, 0.5 m wide every metre across the road."""
    a, e = np.asarray(c.shape[0], float), np.asarray(c.shape[-1], float)
    span = float(np.linalg.norm(e - a))
    u = (e - a) / max(span, 1e-9)
    v = np.array([-u[1], u[0]]) * (c.width / 2 - 0.2)
    out = []
    for t in np.arange(0.55, span - 0.3, 1.0):
        m = a + u * t
        out.append(np.array([m - 0.25 * u - v, m + 0.25 * u - v, m + 0.25 * u + v,
                             m - 0.25 * u + v]))
    return out


def draw_traffic(ax, actors: Actors | None = None, lights: tuple[Light, ...] | None = None,
                 crossings: tuple[Crossing, ...] | None = None) -> None:
    """Draw the zebras, the cars (in their colours), the pedestrians and each light (a dot
    in its state at its stop line) onto a matplotlib axis with `draw_town` on it."""
    for c in crossings or ():
        for stripe in _zebra_stripes(c):
            ax.add_patch(PolygonPatch(stripe, closed=True, fc="#ebebe6", ec="none", zorder=3.5))
    if actors is not None and len(actors):
        on = actors.active
        car = on & (actors.kind != PEDESTRIAN)
        corners = _box_corners(actors.x[car], actors.y[car], actors.yaw[car],
                               actors.length[car], actors.width[car])
        for poly, col in zip(corners, actors.colour[car], strict=True):
            ax.add_patch(PolygonPatch(poly, closed=True, fc=CAR_PAINT[int(col) % len(CAR_PAINT)],
                                      ec="black", lw=0.4, zorder=5.5))
        ped = on & (actors.kind == PEDESTRIAN)
        ax.scatter(actors.x[ped], actors.y[ped], s=6, zorder=5.6, edgecolors="black",
                   linewidths=0.3, c=[SHIRTS[int(k) % len(SHIRTS)] for k in actors.colour[ped]])
    for lt in lights or ():
        ax.plot(*lt.stop_line, "o", ms=3, color=np.array(LIGHT_COLOURS[lt.state]) / 255,
                mec="black", mew=0.3, zorder=5.7)


def draw_town(ax, town: Town, route: Route | None = None, props: bool = True) -> None:
    """Draw sidewalks, road surface, props and (optionally) a route onto a matplotlib axis."""
    ax.set_facecolor(GRASS)
    half_road = town.lane_width
    for layer, width, colour in ((0, half_road + town.sidewalk_width, SIDEWALK),
                                 (1, half_road, ROAD)):
        for r in town.roads:
            for pc in r.pieces:
                ax.add_patch(PolygonPatch(_band(pc, width), closed=True, fc=colour, ec="none",
                                          zorder=1 + layer))
        for ln in town.lanes:
            if ln.element in town.junction_by_id:
                ax.add_patch(PolygonPatch(_band(ln.piece, town.lane_width / 2 + (
                    town.sidewalk_width if layer == 0 else 0.0)), closed=True, fc=colour,
                    ec="none", zorder=1 + layer))
    for r in town.roads:
        for pc in r.pieces:
            pts = sample_piece(pc, 1.0)
            ax.plot(pts[:, 0], pts[:, 1], color="white", lw=0.4, ls=(0, (4, 4)), zorder=3)
    if props:
        for p in town.props:
            ax.add_patch(PolygonPatch(_prop_polygon(p), closed=True, fc=PROP_COLOURS[p.kind],
                                      ec="none", zorder=4))
    if route is not None:
        codes = route.maneuver
        start = 0
        for k in range(1, len(codes) + 1):
            if k == len(codes) or codes[k] != codes[start]:
                sl = slice(start, min(k + 1, len(codes)))
                ax.plot(route.x[sl], route.y[sl], color=MANEUVER_COLOURS[
                    Maneuver.from_code(int(codes[start]))], lw=2.5, zorder=5,
                    solid_capstyle="butt")
                start = k
        ax.plot(route.x[0], route.y[0], "o", color="white", mec="black", ms=7, zorder=6)
        ax.plot(route.x[-1], route.y[-1], "*", color="yellow", mec="black", ms=12, zorder=6)
    xmin, ymin, xmax, ymax = town.bounds()
    ax.set_xlim(xmin - 10, xmax + 10)
    ax.set_ylim(ymin - 10, ymax + 10)
    ax.set_aspect("equal")


def save_town_picture(town: Town, out: str | Path, route: Route | None = None,
                      title: str | None = None, dpi: int = 150, actors: Actors | None = None,
                      lights: tuple[Light, ...] | None = None,
                      crossings: tuple[Crossing, ...] | None = None) -> Path:
    """The bird's-eye PNG of a town, with a route and a legend of its maneuvers, and the
    traffic of one moment when given (`draw_traffic`)."""
    xmin, ymin, xmax, ymax = town.bounds()
    aspect = (ymax - ymin + 20) / (xmax - xmin + 20)
    fig, ax = plt.subplots(figsize=(10, max(4.0, 10 * aspect) + 0.6))
    draw_town(ax, town, route)
    draw_traffic(ax, actors, lights, crossings)
    if route is not None:
        from matplotlib.lines import Line2D

        handles = [Line2D([0], [0], color=MANEUVER_COLOURS[m], lw=3, label=m.value)
                   for m in MANEUVERS]
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.04), ncol=5,
                  fontsize=8, frameon=False)
    ax.set_title(title or f"{town.name}: {len(town.junctions)} T-junctions, {town.n_curves} "
                 f"curves, {town.road_length_m / 1000:.2f} km of road", fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


class BirdsEyeView:
    """The top-down map around the car, north-up or heading-up, as an RGB array."""

    def __init__(self, town: Town, px_per_m: float = 2.0) -> None:
        self.town = town
        self.px_per_m = px_per_m
        xmin, ymin, xmax, ymax = town.bounds()
        self.origin = (xmin - 60.0, ymax + 60.0)  # world point of pixel (0, 0)
        w_m, h_m = xmax - xmin + 120.0, ymax - ymin + 120.0
        dpi = 100
        fig = plt.figure(figsize=(w_m * px_per_m / dpi, h_m * px_per_m / dpi), dpi=dpi)
        ax = fig.add_axes((0, 0, 1, 1))
        draw_town(ax, town)
        ax.set_xlim(xmin - 60.0, xmax + 60.0)
        ax.set_ylim(ymin - 60.0, ymax + 60.0)
        ax.axis("off")
        fig.canvas.draw()
        self.raster = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy())
        plt.close(fig)
        self.sx = self.raster.width / w_m
        self.sy = self.raster.height / h_m
        self._zebras: tuple | None = None

    def _px(self, x: float, y: float) -> tuple[float, float]:
        return ((x - self.origin[0]) * self.sx, (self.origin[1] - y) * self.sy)

    def _crop_px(self, xy: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """World points (..., 2) in pixels of the crop starting at box's corner."""
        return np.stack([(xy[..., 0] - self.origin[0]) * self.sx - box[0],
                         (self.origin[1] - xy[..., 1]) * self.sy - box[1]], -1)

    def _draw_traffic(self, draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int],
                      centre: tuple[float, float], reach_m: float, actors: Actors | None,
                      lights: tuple[Light, ...] | None,
                      crossings: tuple[Crossing, ...] | None) -> None:
        cx, cy = centre
        if crossings:
            if self._zebras is None or self._zebras[0] != crossings:
                # Built once per set of crossings: they never move.
                self._zebras = (tuple(crossings), np.array([c.shape[0] for c in crossings]),
                                [np.array(_zebra_stripes(c)).reshape(-1, 4, 2)
                                 for c in crossings])
            _, starts, stripes = self._zebras
            near = np.hypot(starts[:, 0] - cx, starts[:, 1] - cy) < reach_m
            for k in np.flatnonzero(near):
                for poly in self._crop_px(stripes[k], box):
                    draw.polygon([tuple(p) for p in poly], fill=ZEBRA)
        if actors is not None and len(actors):
            near = actors.active & (np.hypot(actors.x - cx, actors.y - cy) < reach_m)
            car = near & (actors.kind != PEDESTRIAN)
            corners = self._crop_px(_box_corners(actors.x[car], actors.y[car], actors.yaw[car],
                                                 actors.length[car], actors.width[car]), box)
            for poly, col in zip(corners, actors.colour[car], strict=True):
                rgb = tuple(int(255 * v) for v in CAR_PAINT[int(col) % len(CAR_PAINT)])
                draw.polygon([tuple(p) for p in poly], fill=rgb, outline=(20, 20, 20))
            ped = np.flatnonzero(near & (actors.kind == PEDESTRIAN))
            r = max(1.5, PEDESTRIAN_RADIUS_M * self.sx)
            for k, (u, v) in zip(ped, self._crop_px(np.column_stack(
                    [actors.x[ped], actors.y[ped]]), box), strict=True):
                rgb = tuple(int(255 * c) for c in SHIRTS[int(actors.colour[k]) % len(SHIRTS)])
                draw.ellipse((u - r, v - r, u + r, v + r), fill=rgb, outline=(20, 20, 20))
        r = max(2.0, 0.9 * self.sx)
        for lt in lights or ():
            if math.hypot(lt.stop_line[0] - cx, lt.stop_line[1] - cy) < reach_m:
                u, v = self._crop_px(np.asarray(lt.stop_line), box)
                draw.ellipse((u - r, v - r, u + r, v + r), fill=LIGHT_COLOURS[lt.state],
                             outline=(20, 20, 20))

    def render(self, x: float, y: float, yaw: float, route: Route | None = None,
               size_m: float = 80.0, out_px: int = 240, heading_up: bool = True,
               actors: Actors | None = None, lights: tuple[Light, ...] | None = None,
               crossings: tuple[Crossing, ...] | None = None) -> np.ndarray:
        """The map `size_m` across around the car, the car at the centre pointing up, with
        the traffic of this frame when given (the same `Actors`, `Light`s and `Crossing`s
        the camera draws)."""
        cx, cy = self._px(x, y)
        half = size_m * self.sx / 2 * 1.5
        box = (int(cx - half), int(cy - half), int(cx + half), int(cy + half))
        crop = self.raster.crop(box).convert("RGB")
        draw = ImageDraw.Draw(crop)
        if actors is not None or lights or crossings:
            self._draw_traffic(draw, box, (x, y), size_m * 1.1, actors, lights, crossings)
        if route is not None:
            pts = [self._px(px, py) for px, py in zip(route.x[::6], route.y[::6], strict=True)]
            pts = [(u - box[0], v - box[1]) for u, v in pts]
            draw.line(pts, fill=(255, 200, 0), width=max(2, int(self.sx)))
        c, s = math.cos(yaw), math.sin(yaw)
        corners = [(2.5, 1.0), (2.5, -1.0), (-2.5, -1.0), (-2.5, 1.0)]
        car = [self._px(x + c * a - s * b, y + s * a + c * b) for a, b in corners]
        draw.polygon([(u - box[0], v - box[1]) for u, v in car], fill=(220, 30, 30))
        if heading_up:
            crop = crop.rotate(90.0 - math.degrees(yaw), resample=Image.BILINEAR,
                               center=(half, half))
        inner = size_m * self.sx / 2
        crop = crop.crop((int(half - inner), int(half - inner), int(half + inner),
                          int(half + inner)))
        return np.asarray(crop.resize((out_px, out_px), Image.BILINEAR))
