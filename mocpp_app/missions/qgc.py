"""QGroundControl `.plan` (JSON), laid out key for key as QGroundControl itself saves one.

Checked against plans QGroundControl wrote (MAVSDK's test_plans/qgroundcontrol_sample*.plan and
QGC's dev guide, file_formats/plan.md): top level fileType/geoFence/groundStation/mission/
rallyPoints/version; mission cruiseSpeed/firmwareType/globalPlanAltitudeMode/hoverSpeed/items/
plannedHomePosition/vehicleType/version 2; a positional SimpleItem carries AMSLAltAboveTerrain (null),
Altitude, AltitudeMode (1 relative, 2 AMSL), autoContinue, command, doJumpId (from 1), frame, params,
type; a command without a position (frame 2) has no altitude keys. Keys sorted, 4-space indent.
"""

from __future__ import annotations

import json

from mocpp_app.missions.georef import Georef
from mocpp_app.missions.mavitems import (
    FIRMWARE,
    FRAME_GLOBAL,
    VEHICLE_QUADROTOR,
    VEHICLE_SUBMARINE,
    Item,
)

ALT_MODE_RELATIVE, ALT_MODE_ABSOLUTE = 1, 2  # QGroundControlQmlGlobal::AltMode


def _num(v: float, nd: int) -> float | int:
    r = round(float(v), nd)
    return int(r) if r.is_integer() and abs(r) < 2**53 else r


def _item(item: Item, jump_id: int) -> dict:
    params = [_num(v, 9 if 4 <= k <= 5 else 4) for k, v in enumerate(item.params)]
    out = {
        "autoContinue": True,
        "command": item.command,
        "doJumpId": jump_id,
        "frame": item.frame,
        "params": params,
        "type": "SimpleItem",
    }
    if item.is_nav:
        out["AMSLAltAboveTerrain"] = None
        out["Altitude"] = params[6]
        out["AltitudeMode"] = ALT_MODE_ABSOLUTE if item.frame == FRAME_GLOBAL else ALT_MODE_RELATIVE
    return out


def write_qgc(items: list[Item], georef: Georef, firmware: str, speed: float) -> bytes:
    home = georef.home
    mission = {
        "cruiseSpeed": _num(speed, 3),
        "firmwareType": FIRMWARE[firmware],
        "globalPlanAltitudeMode": ALT_MODE_ABSOLUTE if georef.mode == "amsl" else ALT_MODE_RELATIVE,
        "hoverSpeed": _num(speed, 3),
        "items": [_item(it, k + 1) for k, it in enumerate(items)],
        "plannedHomePosition": [_num(home[0], 9), _num(home[1], 9), _num(home[2], 3)],
        "vehicleType": VEHICLE_SUBMARINE if georef.mode == "depth" else VEHICLE_QUADROTOR,
        "version": 2,
    }
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": mission,
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return (json.dumps(doc, indent=4, sort_keys=True, allow_nan=False) + "\n").encode()
