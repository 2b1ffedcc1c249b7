"""The paper's homogeneous transform between the world and the car's frame (PAPER.md s.1).

    T_world<-car = [[cos phi_c, -sin phi_c, 0, X_c],
                    [sin phi_c,  cos phi_c, 0, Y_c],
                    [0,          0,         1, Z_c],
                    [0,          0,         0, 1  ]]

Waypoints go to the car frame with its inverse. The car frame has x forward and y to the
left. The env's hot loop uses the equivalent 2-D rotation (`to_car_frame_2d`); a test keeps
the two equal.
"""

from __future__ import annotations

import math

import numpy as np


def car_to_world(x_c: float, y_c: float, yaw: float, z_c: float = 0.0) -> np.ndarray:
    """The 4x4 homogeneous transform taking car-frame points to the world."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x_c], [s, c, 0.0, y_c], [0.0, 0.0, 1.0, z_c],
                     [0.0, 0.0, 0.0, 1.0]])


def world_to_car(x_c: float, y_c: float, yaw: float, z_c: float = 0.0) -> np.ndarray:
    """Inverse of `car_to_world`: R^T and -R^T t, computed in closed form."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, s, 0.0, -(c * x_c + s * y_c)], [-s, c, 0.0, s * x_c - c * y_c],
                     [0.0, 0.0, 1.0, -z_c], [0.0, 0.0, 0.0, 1.0]])


def to_car_frame(points: np.ndarray, x_c: float, y_c: float, yaw: float) -> np.ndarray:
    """World points (n, 2) to the car frame (n, 2) through the homogeneous transform."""
    pts = np.asarray(points, dtype=float)
    hom = np.column_stack([pts, np.zeros(len(pts)), np.ones(len(pts))])
    return (world_to_car(x_c, y_c, yaw) @ hom.T).T[:, :2]


def to_car_frame_2d(xs: np.ndarray, ys: np.ndarray, x_c: float, y_c: float, yaw: float,
                    out: np.ndarray) -> None:
    """`to_car_frame` without building matrices, writing (x0, y0, x1, y1, ...) into `out`."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx = xs - x_c
    dy = ys - y_c
    out[0::2] = c * dx + s * dy
    out[1::2] = c * dy - s * dx
