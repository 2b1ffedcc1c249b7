"""What the car sees: the first-person camera and the look of the world it renders."""

from whydrive.sensors.appearance import PRESETS, Appearance
from whydrive.sensors.camera import Camera, benchmark_fps, render_route_frame

__all__ = ["PRESETS", "Appearance", "Camera", "benchmark_fps", "render_route_frame"]
