"""Towns and what moves in them: roads, lanes, junctions, props, routes. No rendering."""

from whydrive.world.maneuver import MANEUVERS, Maneuver
from whydrive.world.town import Junction, Lane, Prop, Road, Town

__all__ = ["MANEUVERS", "Junction", "Lane", "Maneuver", "Prop", "Road", "Town"]
