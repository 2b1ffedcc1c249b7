"""The ego car: highway-env's kinematic bicycle, without its global lane lookup."""

from __future__ import annotations

from highway_env.vehicle.kinematics import Vehicle


class EgoCar(Vehicle):
    """highway-env's `Vehicle` (5 m x 2 m, modified bicycle model).

    `Vehicle.step` ends with a search over every lane of the network for the closest one;
    the env tracks the car along its route instead (`Route.track`), so that search is
    skipped here.
    """

    def on_state_update(self) -> None:
        return None
