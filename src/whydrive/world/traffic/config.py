"""What moves in a town: `TrafficConfig`, its presets (`none`, `light`, `busy`) and
`traffic_of`, the preset with changed counts that `EnvConfig.traffic` takes."""

from __future__ import annotations

from dataclasses import dataclass, replace

COUNTS = ("cars", "parked_cars", "pedestrians", "jaywalkers")
"""TrafficConfig's actor counts, which `traffic_of` can change in a preset."""


@dataclass(frozen=True)
class TrafficConfig:
    """What moves in a town. `TrafficConfig()` is preset `none`: no actors, no lights.

    Counts: `cars` (driven by SUMO), `parked_cars`, `pedestrians` (walked by SUMO) and
    `jaywalkers` (whydrive's walkers who also cross mid-block). `lights` turns the
    junctions' traffic lights on. Times are whydrive seconds; ranges are (low, high) drawn
    uniformly by seed.
    """

    cars: int = 0
    parked_cars: int = 0
    pedestrians: int = 0
    jaywalkers: int = 0
    lights: bool = False
    far_signals: bool = False
    """Each light also has a head across the junction, on the approach's right, facing the
    cars at its stop line: there the near head is above the camera's view, the far one in
    it (`far_signal_position`). Drawn by the camera only; nothing else changes."""
    # One approach at a time keeps a T-junction's cycle short enough (about 50 s) that a
    # car waits at most some 40 s.
    green_s: tuple[float, float] = (8.0, 15.0)
    """Fixed signals: each green's length. Actuated: each green's longest (maxDur)."""
    signals: str = "actuated"
    """"actuated" (SUMO's gap-actuated control with phase skipping: an approach nobody
    waits at is skipped, a green is held while cars keep coming, up to its maxDur) or
    "fixed" (every phase its drawn length, every cycle)."""
    min_green_s: float = 5.0
    """Actuated signals: each green lasts at least this."""
    yellow_s: float = 3.0
    all_red_s: float = 1.0
    walk_all_red_s: float = 4.0
    """All red between the last car green and the walk phase: with the yellow, 7 s for a car
    that entered at the end of the green to clear the junction and the zebra beyond it
    before anyone starts across (SUMO's pedestrians do not see the ego in their way)."""
    walk_s: tuple[float, float] = (6.0, 10.0)
    walk_clear_s: float = 3.0
    pedestrian_speed: tuple[float, float] = (1.0, 1.8)
    jaywalk_every_s: tuple[float, float] = (20.0, 60.0)
    parked_inset_m: float = 1.15

    def __post_init__(self) -> None:
        for name in COUNTS:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"TrafficConfig.{name} is {v!r}, expected a whole number >= 0")
        for name in ("green_s", "walk_s", "pedestrian_speed", "jaywalk_every_s"):
            v = getattr(self, name)
            if not (isinstance(v, tuple) and len(v) == 2 and 0 < v[0] <= v[1]):
                raise ValueError(f"TrafficConfig.{name} is {v!r}, expected (low, high) with "
                                 f"0 < low <= high")
        if self.signals not in ("actuated", "fixed"):
            raise ValueError(f"TrafficConfig.signals is {self.signals!r}, expected 'actuated' "
                             f"or 'fixed'")
        for name in ("yellow_s", "all_red_s", "walk_clear_s", "parked_inset_m",
                     "min_green_s", "walk_all_red_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrafficConfig.{name} is {getattr(self, name)!r}, expected "
                                 f"a positive number")

    @property
    def is_none(self) -> bool:
        """No actors and no lights: nothing to simulate."""
        return not (self.cars or self.parked_cars or self.pedestrians or self.jaywalkers
                    or self.lights)

    @property
    def needs_sumo(self) -> bool:
        return bool(self.cars or self.pedestrians or self.jaywalkers or self.lights)

    @property
    def n_actors(self) -> int:
        return sum(getattr(self, name) for name in COUNTS)

    @classmethod
    def preset(cls, name: str) -> TrafficConfig:
        """`none`, `light` or `busy`."""
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown traffic preset {name!r}: expected one of "
                             f"{', '.join(PRESETS)}") from None

    def with_counts(self, **counts: int) -> TrafficConfig:
        """This config with some counts changed, e.g. `with_counts(cars=30)`."""
        return replace(self, **counts)


PRESETS: dict[str, TrafficConfig] = {
    "none": TrafficConfig(),
    "light": TrafficConfig(cars=8, parked_cars=6, pedestrians=8, jaywalkers=1, lights=True),
    "busy": TrafficConfig(cars=24, parked_cars=16, pedestrians=22, jaywalkers=3, lights=True),
}


def traffic_of(preset: str, far_signals: bool = False,
               **counts: int | None) -> str | TrafficConfig:
    """What `EnvConfig.traffic` takes for a preset, with far-side heads or without and with
    some of its counts changed (`counts`, e.g. `jaywalkers=30`; None keeps the preset's): the
    name itself when nothing is changed, so that configs saved before far heads or count
    overrides existed read the same."""
    counts = {k: v for k, v in counts.items() if v is not None}
    if not far_signals and not counts:
        return preset
    if preset == "none":
        what = "far_signals" if far_signals else ", ".join(sorted(counts))
        raise ValueError(f"{what} is set with traffic none; expected traffic light or busy "
                         f"(the counts and far heads change a preset with traffic)")
    for name in counts:
        if name not in COUNTS:
            raise ValueError(f"traffic count {name!r} is unknown: expected one of "
                             f"{', '.join(COUNTS)}")
    return replace(TrafficConfig.preset(preset), far_signals=far_signals, **counts)
