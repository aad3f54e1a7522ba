"""The MAVLink mission items of a route, shared by the QGroundControl `.plan` and `QGC WPL 110` writers.

Per waypoint one MAV_CMD_NAV_WAYPOINT (16) with the yaw in param 4: the compass heading held on the
edge that reaches it (PX4 turns to a waypoint's yaw as soon as it heads for it, that is on leaving the
previous waypoint: the model's "turn at the waypoint, then fly the edge"). ArduPilot ignores param 4
on copters and subs, so for it a MAV_CMD_CONDITION_YAW (115) after each waypoint sets the heading of
the edge that leaves it. The camera: MAV_CMD_DO_SET_CAM_TRIGG_DIST (206) = snapshot spacing after the
first waypoint (param 3 = 1: one photo right there, as the model also shoots both ends), 0 (off) after
the last inspecting waypoint, so a return leg takes no photos.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocpp_app.missions.georef import Georef
from mocpp_app.missions.route import Route

NAV_WAYPOINT = 16
CONDITION_YAW = 115
DO_SET_CAM_TRIGG_DIST = 206
FRAME_GLOBAL = 0  # altitude AMSL
FRAME_MISSION = 2  # no position
FRAME_GLOBAL_RELATIVE_ALT = 3  # altitude above home
FIRMWARE = {"px4": 12, "ardupilot": 3}  # MAV_AUTOPILOT
VEHICLE_QUADROTOR, VEHICLE_SUBMARINE = 2, 12  # MAV_TYPE


@dataclass(frozen=True)
class Item:
    command: int
    frame: int
    params: tuple[float, float, float, float, float, float, float]

    @property
    def is_nav(self) -> bool:
        return self.command == NAV_WAYPOINT


def position_frame(georef: Georef) -> int:
    return FRAME_GLOBAL if georef.mode == "amsl" else FRAME_GLOBAL_RELATIVE_ALT


def mission_items(
    route: Route,
    georef: Georef,
    spacing: float,
    firmware: str,
    yaw_rate: float,
    accept_radius: float,
) -> list[Item]:
    """Every mission item after home, in order."""
    lat, lon, alt = georef.to_geodetic(route.points)
    arrive = georef.heading(route.arrival_yaw())
    leave = georef.heading(route.waypoint_yaw())
    frame = position_frame(georef)
    last_inspect = int(np.flatnonzero(route.inspect)[-1]) + 1  # waypoint that ends the last inspecting edge
    items: list[Item] = []
    for j in range(len(route.points)):
        items.append(
            Item(NAV_WAYPOINT, frame, (0.0, accept_radius, 0.0, float(arrive[j]), lat[j], lon[j], alt[j]))
        )
        if j == last_inspect:  # camera off before anything else (ArduPilot holds DO items behind a yaw)
            items.append(Item(DO_SET_CAM_TRIGG_DIST, FRAME_MISSION, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)))
        if firmware == "ardupilot" and j < len(route.points) - 1:
            # param 3 = 0: the shorter way round; param 4 = 0: an absolute heading
            items.append(
                Item(CONDITION_YAW, FRAME_MISSION, (float(leave[j]), yaw_rate, 0.0, 0.0, 0.0, 0.0, 0.0))
            )
        if j == 0:  # after the turn, so the first photo has the first edge's heading
            items.append(Item(DO_SET_CAM_TRIGG_DIST, FRAME_MISSION, (spacing, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)))
    return items
