"""MAVLink waypoint text (`QGC WPL 110`), which Mission Planner, MAVProxy and QGroundControl load.

Line 1 `QGC WPL 110`; then one tab-separated line per item: index, current, frame, command, param 1-4,
latitude, longitude, altitude, autocontinue (mavlink.io file_formats). Item 0 is the home position
(frame 0, altitude AMSL; for an AUV the surface), as Mission Planner writes it. Latitude and longitude
with 8 decimals (about 1 mm).
"""

from __future__ import annotations

from mocpp_app.missions.georef import Georef
from mocpp_app.missions.mavitems import FRAME_GLOBAL, NAV_WAYPOINT, Item


def _fmt(v: float, nd: int) -> str:
    text = f"{float(v):.{nd}f}"
    return "0" if float(text) == 0 else text


def write_wpl(items: list[Item], georef: Georef) -> bytes:
    lat, lon, alt = georef.home
    rows = [
        "QGC WPL 110",
        "\t".join(
            [
                "0",
                "1",
                str(FRAME_GLOBAL),
                str(NAV_WAYPOINT),
                "0",
                "0",
                "0",
                "0",
                _fmt(lat, 8),
                _fmt(lon, 8),
                _fmt(alt, 3),
                "1",
            ]
        ),
    ]
    for k, it in enumerate(items, start=1):
        p = it.params
        fields = [str(k), "0", str(it.frame), str(it.command)]
        fields += [_fmt(v, 6) for v in p[:4]]
        fields += [_fmt(p[4], 8), _fmt(p[5], 8), _fmt(p[6], 3), "1"]
        rows.append("\t".join(fields))
    return ("\n".join(rows) + "\n").encode()
