"""The five action categories of the paper (PAPER.md section 2)."""

from __future__ import annotations

from enum import Enum


class Maneuver(str, Enum):
    """What the car does at a point of its route.

    `turn_left`/`turn_right` follow a road that bends; the `_at_junction` variants take a
    branch at a T-junction, where the car had another way to go (paper, section 2).
    """

    GO_STRAIGHT = "go_straight"
    TURN_LEFT = "turn_left"
    TURN_RIGHT = "turn_right"
    TURN_LEFT_AT_JUNCTION = "turn_left_at_junction"
    TURN_RIGHT_AT_JUNCTION = "turn_right_at_junction"

    @property
    def code(self) -> int:
        return MANEUVERS.index(self)

    @classmethod
    def from_code(cls, code: int) -> Maneuver:
        return MANEUVERS[code]

    def mirrored(self) -> Maneuver:
        """The maneuver seen in a left-right mirrored world."""
        return _MIRROR[self]


MANEUVERS: tuple[Maneuver, ...] = tuple(Maneuver)
_MIRROR = {
    Maneuver.GO_STRAIGHT: Maneuver.GO_STRAIGHT,
    Maneuver.TURN_LEFT: Maneuver.TURN_RIGHT,
    Maneuver.TURN_RIGHT: Maneuver.TURN_LEFT,
    Maneuver.TURN_LEFT_AT_JUNCTION: Maneuver.TURN_RIGHT_AT_JUNCTION,
    Maneuver.TURN_RIGHT_AT_JUNCTION: Maneuver.TURN_LEFT_AT_JUNCTION,
}
