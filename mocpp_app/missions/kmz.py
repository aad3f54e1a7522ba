"""DJI WPML mission: a KMZ (zip) with `wpmz/template.kml` and `wpmz/waylines.wpml`.

Structure from DJI's Cloud API documentation (dji-wpml: overview, template.kml, waylines.wpml, common
elements), namespace `http://www.dji.com/wpmz/1.0.2` beside KML 2.2. Each waypoint: heading mode
`fixed` (the aircraft keeps the yaw it has after the waypoint's actions) with a `reachPoint` action
group that first turns the aircraft (`rotateYaw`, heading clockwise from north in [-180, 180]) to the
yaw of the edge it is about to fly and sets the gimbal pitch (`gimbalRotate`) of the model's
horizontal camera; turn mode `toPointAndStopWithDiscontinuityCurvature` (stop at the point, then turn,
then fly straight: the model's motion). A `multipleDistance` action group takes a photo every
`snapshot_spacing` metres from the first waypoint to the last inspecting one. Heights are relative to
the take-off point (`relativeToStartPoint`): DJI's absolute mode is WGS84 ellipsoidal height, which
needs a geoid model that mocpp does not have, so AMSL and depth modes are refused for this format.
"""

from __future__ import annotations

import io
import time
import xml.etree.ElementTree as ET
import zipfile

import numpy as np

from mocpp_app.errors import MocppError
from mocpp_app.missions.georef import Georef, wrap180
from mocpp_app.missions.route import Route

KML_NS = "http://www.opengis.net/kml/2.2"
WPML_NS = "http://www.dji.com/wpmz/1.0.2"
TURN_MODE = "toPointAndStopWithDiscontinuityCurvature"
KML_TAGS = {"kml", "Document", "Folder", "Placemark", "Point", "coordinates"}  # the rest are wpml:
ET.register_namespace("", KML_NS)
ET.register_namespace("wpml", WPML_NS)


def _k(tag: str) -> str:
    return f"{{{KML_NS}}}{tag}"


def _w(tag: str) -> str:
    return f"{{{WPML_NS}}}{tag}"


def _sub(parent: ET.Element, tag: str, text: object | None = None) -> ET.Element:
    el = ET.SubElement(parent, _k(tag) if tag in KML_TAGS else _w(tag))
    if text is not None:
        el.text = str(text)
    return el


def _f(v: float, nd: int = 3) -> str:
    text = f"{float(v):.{nd}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _mission_config(doc: ET.Element, opts: dict) -> None:
    mc = _sub(doc, "missionConfig")
    _sub(mc, "flyToWaylineMode", "safely")
    _sub(mc, "finishAction", "noAction")
    _sub(mc, "exitOnRCLost", "executeLostAction")
    _sub(mc, "executeRCLostAction", "hover")
    _sub(mc, "takeOffSecurityHeight", _f(opts["takeoff_height"]))
    _sub(mc, "globalTransitionalSpeed", _f(opts["speed"]))
    _sub(mc, "globalRTHHeight", _f(opts["rth_height"]))
    di = _sub(mc, "droneInfo")
    _sub(di, "droneEnumValue", opts["drone_enum"])
    _sub(di, "droneSubEnumValue", opts["drone_sub_enum"])
    pi = _sub(mc, "payloadInfo")
    _sub(pi, "payloadEnumValue", opts["payload_enum"])
    _sub(pi, "payloadPositionIndex", 0)


def _heading_param(pm: ET.Element, heading: float, tag: str = "waypointHeadingParam") -> None:
    hp = _sub(pm, tag)
    _sub(hp, "waypointHeadingMode", "fixed")
    _sub(hp, "waypointHeadingAngle", _f(heading, 2))
    _sub(hp, "waypointPoiPoint", "0.000000,0.000000,0.000000")
    _sub(hp, "waypointHeadingPathMode", "followBadArc")


def _actions(pm: ET.Element, j: int, heading: float, turn: float, pitch: float, ids: list[int]) -> None:
    ag = _sub(pm, "actionGroup")
    _sub(ag, "actionGroupId", ids[0])
    ids[0] += 1
    _sub(ag, "actionGroupStartIndex", j)
    _sub(ag, "actionGroupEndIndex", j)
    _sub(ag, "actionGroupMode", "sequence")
    _sub(_sub(ag, "actionTrigger"), "actionTriggerType", "reachPoint")
    a = _sub(ag, "action")
    _sub(a, "actionId", 0)
    _sub(a, "actionActuatorFunc", "rotateYaw")
    p = _sub(a, "actionActuatorFuncParam")
    _sub(p, "aircraftHeading", _f(heading, 2))
    _sub(p, "aircraftPathMode", "clockwise" if turn >= 0 else "counterClockwise")
    a = _sub(ag, "action")
    _sub(a, "actionId", 1)
    _sub(a, "actionActuatorFunc", "gimbalRotate")
    p = _sub(a, "actionActuatorFuncParam")
    _sub(p, "gimbalHeadingYawBase", "north")
    _sub(p, "gimbalRotateMode", "absoluteAngle")
    _sub(p, "gimbalPitchRotateEnable", 1)
    _sub(p, "gimbalPitchRotateAngle", _f(pitch, 2))
    _sub(p, "gimbalRollRotateEnable", 0)
    _sub(p, "gimbalRollRotateAngle", 0)
    _sub(p, "gimbalYawRotateEnable", 0)
    _sub(p, "gimbalYawRotateAngle", 0)
    _sub(p, "gimbalRotateTimeEnable", 0)
    _sub(p, "gimbalRotateTime", 0)
    _sub(p, "payloadPositionIndex", 0)


def _photo_group(pm: ET.Element, start: int, end: int, spacing: float, ids: list[int]) -> None:
    ag = _sub(pm, "actionGroup")
    _sub(ag, "actionGroupId", ids[0])
    ids[0] += 1
    _sub(ag, "actionGroupStartIndex", start)
    _sub(ag, "actionGroupEndIndex", end)
    _sub(ag, "actionGroupMode", "sequence")
    tr = _sub(ag, "actionTrigger")
    _sub(tr, "actionTriggerType", "multipleDistance")
    _sub(tr, "actionTriggerParam", _f(spacing))
    a = _sub(ag, "action")
    _sub(a, "actionId", 0)
    _sub(a, "actionActuatorFunc", "takePhoto")
    p = _sub(a, "actionActuatorFuncParam")
    _sub(p, "fileSuffix", "mocpp")
    _sub(p, "payloadPositionIndex", 0)


def _document(kind: str, route: Route, georef: Georef, spacing: float, pitch: float, opts: dict) -> bytes:
    lat, lon, alt = georef.to_geodetic(route.points)
    leave = wrap180(georef.heading(route.waypoint_yaw()))
    turn = np.append(0.0, wrap180(np.diff(leave)))
    last_inspect = int(np.flatnonzero(route.inspect)[-1]) + 1
    root = ET.Element(_k("kml"))
    doc = _sub(root, "Document")
    if kind == "template":
        now = str(int(time.time() * 1000))
        _sub(doc, "author", "mocpp")
        _sub(doc, "createTime", now)
        _sub(doc, "updateTime", now)
    _mission_config(doc, opts)
    folder = _sub(doc, "Folder")
    if kind == "template":
        _sub(folder, "templateType", "waypoint")
        _sub(folder, "templateId", 0)
        cs = _sub(folder, "waylineCoordinateSysParam")
        _sub(cs, "coordinateMode", "WGS84")
        _sub(cs, "heightMode", "relativeToStartPoint")
        _sub(folder, "autoFlightSpeed", _f(opts["speed"]))
        _sub(folder, "globalHeight", _f(float(np.max(alt))))
        _sub(folder, "caliFlightEnable", 0)
        _sub(folder, "gimbalPitchMode", "usePointSetting")
        _heading_param(folder, float(leave[0]), "globalWaypointHeadingParam")
        _sub(folder, "globalWaypointTurnMode", TURN_MODE)
        _sub(folder, "globalUseStraightLine", 1)
    else:
        _sub(folder, "templateId", 0)
        _sub(folder, "executeHeightMode", "relativeToStartPoint")
        _sub(folder, "waylineId", 0)
        _sub(folder, "autoFlightSpeed", _f(opts["speed"]))
    ids = [0]
    for j in range(len(route.points)):
        pm = _sub(folder, "Placemark")
        _sub(_sub(pm, "Point"), "coordinates", f"{lon[j]:.8f},{lat[j]:.8f}")
        _sub(pm, "index", j)
        if kind == "template":
            _sub(pm, "ellipsoidHeight", _f(alt[j]))  # equal to height in relativeToStartPoint mode
            _sub(pm, "height", _f(alt[j]))
            _sub(pm, "useGlobalHeight", 0)
            _sub(pm, "useGlobalSpeed", 1)
            _sub(pm, "useGlobalHeadingParam", 0)
            _heading_param(pm, float(leave[j]))
            _sub(pm, "useGlobalTurnParam", 1)
            _sub(pm, "gimbalPitchAngle", _f(pitch, 2))
        else:
            _sub(pm, "executeHeight", _f(alt[j]))
            _sub(pm, "waypointSpeed", _f(opts["speed"]))
            _heading_param(pm, float(leave[j]))
            tp = _sub(pm, "waypointTurnParam")
            _sub(tp, "waypointTurnMode", TURN_MODE)
            _sub(tp, "waypointTurnDampingDist", 0)
            _sub(pm, "useStraightLine", 1)
        _actions(pm, j, float(leave[j]), float(turn[j]), pitch, ids)
        if j == 0:
            _photo_group(pm, 0, last_inspect, spacing, ids)
    ET.indent(root, space="  ")
    return b'<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="utf-8") + b"\n"


def write_kmz(route: Route, georef: Georef, spacing: float, pitch: float, opts: dict) -> bytes:
    """The KMZ bytes; `opts` holds speed, time_s and the DJI enums (drone_enum, payload_enum, ...)."""
    if georef.mode != "relative":
        raise MocppError(
            "--format kmz needs --altitude-mode relative (DJI's absolute heights are WGS84 ellipsoidal,"
            " and DJI waylines are for drones, not AUVs)"
        )
    speed = float(opts["speed"])
    if not 1.0 <= speed <= 15.0:
        raise MocppError(f"--format kmz: DJI waylines fly at 1-15 m/s, got --speed {speed:g}")
    _, _, alt = georef.to_geodetic(route.points)
    opts = dict(opts)
    opts.setdefault("takeoff_height", float(np.clip(alt[0], 1.2, 1500.0)))
    opts.setdefault("rth_height", float(np.clip(np.max(alt) + 5.0, 2.0, 1500.0)))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, kind in (("wpmz/template.kml", "template"), ("wpmz/waylines.wpml", "waylines")):
            info = zipfile.ZipInfo(name, date_time=time.localtime()[:6])
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, _document(kind, route, georef, spacing, pitch, opts))
        zf.writestr(zipfile.ZipInfo("wpmz/res/", date_time=time.localtime()[:6]), b"")
    return buf.getvalue()
