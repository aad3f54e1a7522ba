"""Run files (mocpp-run/1), plan files (mocpp-plan/1) and the sessions folder; all writes atomic."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import stat
import tempfile
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from mocpp_app import provenance
from mocpp_app.errors import MocppError

RUN_FORMAT = "mocpp-run/1"
PLAN_FORMAT = "mocpp-plan/1"
SESSION_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,80}$")


MAX_JSON_BYTES = 128 * 1024 * 1024  # a run file of the manifold's biggest runs is a few MB
MAX_COORD = 1e7  # metres; a waypoint farther than this from the mesh origin is not a position


def show_path(path: str | Path) -> str:
    """A path as one printable line (control characters escaped), for error messages."""
    text = str(path)
    return text if text.isprintable() else repr(text)[1:-1]


def _first_nonfinite(data: Any) -> str | None:
    """Where the first NaN/inf (or non-JSON value) sits in `data`, as `a.b[3]`; None when clean."""
    stack: list[tuple[str, Any]] = [("", data)]
    while stack:
        where, obj = stack.pop()
        if isinstance(obj, dict):
            stack.extend((f"{where}.{k}" if where else str(k), v) for k, v in obj.items())
        elif isinstance(obj, list | tuple):
            stack.extend((f"{where}[{i}]", v) for i, v in enumerate(obj))
        elif isinstance(obj, float) and not math.isfinite(obj):
            return where or "(top level)"
    return None


def dumps_finite(data: Any, path: str | Path | None = None, **kwargs: Any) -> str:
    """JSON text of `data`, refusing NaN/inf (and what JSON cannot hold) with a one-line MocppError."""
    kwargs.setdefault("separators", (",", ":"))
    label = f"{show_path(path)}: " if path is not None else ""
    try:
        return json.dumps(data, allow_nan=False, **kwargs)
    except ValueError:
        where = _first_nonfinite(data)
        raise MocppError(f"{label}refusing to write a non-finite number (NaN or inf) at {where}") from None
    except (TypeError, RecursionError) as exc:
        raise MocppError(f"{label}cannot be written as JSON ({str(exc).splitlines()[0][:80]})") from None


def _file_mode() -> int:
    """The mode a plain `open(path, "w")` would give (0644 under the usual umask 022): mkstemp's
    temporary files are 0600, and the renamed file must get the user's normal permissions."""
    mask = os.umask(0o022)  # read the umask (no reader exists) and put it back at once
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()  # read once, at import: os.umask is process-wide, not thread-safe


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write to a temporary file beside `path`, fsync, then rename over it, so a reader never sees
    half a file; the file gets the user's normal permissions (FILE_MODE). An OSError (full disk,
    removed folder, permissions) becomes a one-line MocppError and leaves `path` as it was."""
    path = Path(path)
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise MocppError(f"{show_path(path)}: cannot write ({exc.strerror or exc})") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                Path(tmp).unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    """write_bytes_atomic of UTF-8 text (reports, markdown)."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON atomically (write_bytes_atomic). Non-finite numbers are refused (MocppError)
    before anything is written."""
    write_bytes_atomic(path, dumps_finite(data, path).encode("utf-8"))


def write_json_with_fallback(path: str | Path, data: Any, also: list[Path] | None = None) -> tuple[Path, str]:
    """Write `path`; if that fails keep the data anyway and say where.

    Tries `path`, then `<path>.partial`, then each folder in `also` (e.g. the session folder), then the
    temp folder. Returns (where it was written, the error of the first attempt or "").
    Raises MocppError only when nothing could be written at all (or the data is not JSON).
    """
    path = Path(path)
    dumps_finite(data, path)  # a non-finite number is a bug to report, not a write failure
    try:
        write_json_atomic(path, data)
        return path, ""
    except MocppError as exc:
        first = str(exc)
    name = path.name or "run.json"
    candidates = [path.with_name(name + ".partial")] if path.name else []
    candidates += [Path(d) / (name + ".partial") for d in also or []]
    candidates.append(Path(tempfile.gettempdir()) / f"mocpp-{os.getpid()}-{name}.partial")
    for cand in candidates:
        try:
            write_json_atomic(cand, data)
            return cand, first
        except (MocppError, OSError):
            continue
    raise MocppError(f"{first}; no fallback location was writable either")


MIN_FREE_BYTES = 1024 * 1024


def _probe_dir(folder: Path, label: str) -> None:
    """Prove a file can be made in `folder`, or in its nearest existing ancestor when the folder
    does not exist yet (it is created at the write; nothing is created by the check)."""
    shown = show_path(folder)
    existing = folder
    while not existing.exists():
        if existing.is_symlink():
            raise MocppError(f"{label}: {show_path(existing)} is a broken link")
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise MocppError(f"{label}: {show_path(existing)} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".mocpp-probe-", dir=existing)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        where = shown if existing == folder else f"{show_path(existing)} (to create {shown})"
        raise MocppError(f"{label}: cannot write in {where} ({exc.strerror or exc})") from None
    try:
        st = os.statvfs(existing)
        if st.f_bavail * st.f_frsize < MIN_FREE_BYTES:
            raise MocppError(f"{label}: no space left in {show_path(existing)}")
    except OSError:
        pass


def check_output_file(path: str | Path, label: str = "--out") -> Path:
    """Refuse, before any work, an output file that could not be written at the end.

    Not a folder, not a device or other special file, its folder exists or can be created, and a file
    can be made there (checked by making one). Returns the path.
    """
    text = str(path)
    if not text.strip():
        raise MocppError(f"{label}: an empty path")
    if "\x00" in text:
        raise MocppError(f"{label}: a path with a NUL character")
    p = Path(path)
    shown = show_path(p)
    if text.endswith(os.sep) or p.is_dir():
        raise MocppError(f"{label}: {shown} is a folder; give a file name")
    if p.exists() and not p.is_file():
        raise MocppError(f"{label}: {shown} is not a regular file")
    if len(p.name.encode(errors="surrogateescape")) > 200:
        raise MocppError(f"{label}: the file name is too long (over 200 bytes)")
    _probe_dir(p.parent if str(p.parent) else Path("."), label)
    return p


def check_output_dir(path: str | Path, label: str = "--out") -> Path:
    """Refuse, before any work, an output folder that cannot be created or written in."""
    text = str(path)
    if not text.strip():
        raise MocppError(f"{label}: an empty path")
    if "\x00" in text:
        raise MocppError(f"{label}: a path with a NUL character")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise MocppError(f"{label}: {show_path(p)} is a file, not a folder")
    _probe_dir(p, label)
    return p


def read_json(path: str | Path, what: str = "file", max_bytes: int = MAX_JSON_BYTES) -> dict[str, Any]:
    """A JSON object from a file; any problem with the file or its text is one MocppError line.

    Survives hostile input: directories, unreadable or huge files, non-UTF-8 bytes, deep nesting,
    5000-digit integers, NaN/Infinity literals and floats that overflow to inf (all refused).
    """
    shown = show_path(path)
    try:
        with open(path, "rb") as fh:
            if stat.S_ISCHR(os.fstat(fh.fileno()).st_mode) or stat.S_ISBLK(os.fstat(fh.fileno()).st_mode):
                raise MocppError(f"{shown}: is a device, not a {what}")
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise MocppError(f"{shown}: no such {what}") from None
    except IsADirectoryError:
        raise MocppError(f"{shown}: is a directory, not a {what}") from None
    except PermissionError:
        raise MocppError(f"{shown}: cannot read the {what} (permission denied)") from None
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise MocppError(f"{shown}: cannot read the {what} ({reason})") from None
    if len(raw) > max_bytes:
        raise MocppError(f"{shown}: the {what} is larger than {max_bytes // (1024 * 1024)} MiB")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MocppError(f"{shown}: not a JSON {what} (not UTF-8 text at byte {exc.start})") from None

    def bad_constant(name: str) -> Any:
        raise _NonFinite(name)

    def finite_float(token: str) -> float:
        value = float(token)
        if not math.isfinite(value):
            raise _NonFinite(token[:20])
        return value

    try:
        data = json.loads(text, parse_constant=bad_constant, parse_float=finite_float)
    except _NonFinite as exc:
        raise MocppError(f"{shown}: the {what} holds a non-finite number ({exc})") from None
    except RecursionError:
        raise MocppError(f"{shown}: the {what} is nested too deeply to be a {what}") from None
    except json.JSONDecodeError as exc:
        raise MocppError(f"{shown}: not a readable JSON {what} ({exc.msg} at line {exc.lineno})") from None
    except (ValueError, MemoryError) as exc:  # e.g. int() limit on a 5000-digit number
        msg = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
        if "integer string conversion" in msg:
            msg = "a number with more than 4300 digits"
        raise MocppError(f"{shown}: not a readable JSON {what} ({msg})") from None
    if not isinstance(data, dict):
        raise MocppError(f"{shown}: a {what} must be a JSON object")
    return data


class _NonFinite(ValueError):
    """NaN, Infinity or an overflowing float in a JSON text."""


# -- validation of loaded files ------------------------------------------------------------------------


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


class _Checker:
    """Field checks that all fail with `<file>: <field> ...` in one line."""

    def __init__(self, source: str | Path) -> None:
        self.source = show_path(source)

    def fail(self, field: str, message: str) -> MocppError:
        return MocppError(f"{self.source}: {field} {message}")

    def num(
        self,
        obj: dict,
        key: str,
        field: str,
        low: float | None = None,
        high: float | None = None,
        optional: bool = False,
    ) -> float | None:
        v = obj.get(key)
        if v is None and optional:
            return None
        if not _is_num(v):
            raise self.fail(field, f"must be a finite number, got {_short(v)}")
        if low is not None and v < low or high is not None and v > high:
            span = f"lie in [{low:g}, {high:g}]" if high is not None and low is not None else None
            span = span or (f"be at least {low:g}" if low is not None else f"be at most {high:g}")
            raise self.fail(field, f"must {span}, got {v}")
        return v

    def integer(
        self, obj: dict, key: str, field: str, low: int | None = None, optional: bool = False
    ) -> int | None:
        v = obj.get(key)
        if v is None and optional:
            return None
        if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
            v = int(v)
        if not _is_int(v):
            raise self.fail(field, f"must be an integer, got {_short(v)}")
        if low is not None and v < low:
            raise self.fail(field, f"must be at least {low}, got {v}")
        return v

    def points(self, value: Any, field: str) -> np.ndarray:
        if not isinstance(value, list) or len(value) < 2:
            raise self.fail(field, "must be a list of at least two [x, y, z] positions")
        rows = []
        for i, w in enumerate(value):
            if isinstance(w, dict):
                w = [w.get("x"), w.get("y"), w.get("z")]
            if not isinstance(w, list | tuple) or len(w) != 3 or not all(_is_num(c) for c in w):
                raise self.fail(f"{field}[{i}]", "must be three finite numbers [x, y, z]")
            if any(abs(c) > MAX_COORD for c in w):
                raise self.fail(f"{field}[{i}]", f"is farther than {MAX_COORD:g} m from the origin")
            rows.append(w)
        return np.asarray(rows, dtype=float)


def _short(v: Any) -> str:
    text = json.dumps(v) if isinstance(v, str | int | float | bool | type(None)) else type(v).__name__
    return text if len(text) <= 40 else text[:37] + "..."


def _check_structure(c: _Checker, doc: dict) -> dict[str, Any]:
    s = doc.get("structure")
    if not isinstance(s, dict):
        raise c.fail('"structure"', "must be an object with name and sha256")
    if not isinstance(s.get("name"), str) or not s["name"]:
        raise c.fail("structure.name", "must be a non-empty string")
    if not isinstance(s.get("sha256"), str) or not re.fullmatch(r"[0-9a-fA-F]{64}", s["sha256"]):
        raise c.fail("structure.sha256", "must be the mesh's 64-digit sha256")
    for key in ("area",):
        c.num(s, key, f"structure.{key}", low=0.0, optional=True)
    c.integer(s, "triangles", "structure.triangles", low=0, optional=True)
    ext = s.get("extents")
    if ext is not None and (not isinstance(ext, list) or len(ext) != 3 or not all(_is_num(v) for v in ext)):
        raise c.fail("structure.extents", "must be three finite numbers")
    return dict(s)


def _check_settings(c: _Checker, doc: dict) -> dict[str, Any]:
    s = doc.get("settings")
    if not isinstance(s, dict):
        raise c.fail('"settings"', "must be an object of model settings")
    for key, v in s.items():
        if key == "cameras":
            continue
        if not (isinstance(v, bool | str) or v is None or _is_num(v)):
            raise c.fail(f"settings.{key}", f"must be a finite number, got {_short(v)}")
    return dict(s)


def _check_planner(c: _Checker, doc: dict) -> dict[str, Any]:
    p = doc.get("planner")
    if isinstance(p, str) and p:
        return {"name": p, "params": {}, "seed": None}
    if not isinstance(p, dict) or not isinstance(p.get("name"), str) or not p["name"]:
        raise c.fail('"planner"', 'must be an object with a "name" string (or the planner\'s name)')
    params = p.get("params")
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise c.fail("planner.params", "must be an object")
    seed = c.integer(p, "seed", "planner.seed", optional=True)
    return {**p, "params": dict(params), "seed": seed}


def _check_plan(c: _Checker, plan: Any, i: int, yaw_of: Callable[[np.ndarray], Any] | None) -> dict:
    field = f"plans[{i}]"
    if not isinstance(plan, dict):
        raise c.fail(field, "must be an object")
    pid = c.integer(plan, "id", f"{field}.id")
    out = dict(plan)
    out["id"] = pid
    out["coverage_score"] = c.num(plan, "coverage_score", f"{field}.coverage_score", 0.0, 1.0)
    out["energy"] = c.num(plan, "energy", f"{field}.energy", low=0.0)
    out["collisions"] = c.integer(plan, "collisions", f"{field}.collisions", low=0)
    nd = plan.get("nondominated", False)
    if not isinstance(nd, bool):
        raise c.fail(f"{field}.nondominated", f"must be true or false, got {_short(nd)}")
    out["nondominated"] = nd
    pts = c.points(plan.get("waypoints"), f"{field}.waypoints")
    out["waypoints"] = pts.tolist()
    ids = plan.get("waypoint_ids")
    if ids is not None and (
        not isinstance(ids, list) or len(ids) != len(pts) or not all(_is_int(v) and v >= 0 for v in ids)
    ):
        raise c.fail(f"{field}.waypoint_ids", "must be null or one non-negative integer per waypoint")
    yaw = plan.get("yaw_deg")
    good = isinstance(yaw, list) and len(yaw) == len(pts) - 1 and all(_is_num(v) for v in yaw)
    if not good:
        if yaw_of is None:
            n = len(yaw) if isinstance(yaw, list) else "no"
            raise c.fail(f"{field}.yaw_deg", f"must be {len(pts) - 1} finite headings (one an edge), got {n}")
        yaw = [round(float(v), 3) for v in yaw_of(pts)]
    out["yaw_deg"] = [float(v) for v in yaw]
    return out


def _check_history(c: _Checker, doc: dict) -> list[dict[str, Any]]:
    hist = doc.get("history")
    if hist is None:
        return []
    if not isinstance(hist, list):
        raise c.fail('"history"', "must be a list")
    out = []
    for i, h in enumerate(hist):
        field = f"history[{i}]"
        if not isinstance(h, dict):
            raise c.fail(field, "must be an object")
        c.integer(h, "generation", f"{field}.generation", low=0)
        c.integer(h, "evaluations", f"{field}.evaluations", low=0)
        c.num(h, "hypervolume", f"{field}.hypervolume", optional=True)
        c.num(h, "elapsed_s", f"{field}.elapsed_s", optional=True)
        front = h.get("front", [])
        if not isinstance(front, list) or not all(
            isinstance(pt, list) and len(pt) == 2 and all(_is_num(v) for v in pt) for pt in front
        ):
            raise c.fail(f"{field}.front", "must be a list of [coverage_score, energy] pairs")
        out.append(h)
    return out


def _check_header(c: _Checker, doc: Any, fmt: str, what: str) -> dict[str, Any]:
    """What run and plan files share: a JSON object of format `fmt` with a structure and settings
    block; returns a copy with those two checked (the caller checks the rest)."""
    if not isinstance(doc, dict):
        raise c.fail(what, "must be a JSON object")
    if doc.get("format") != fmt:
        raise c.fail('"format"', f"must be {fmt!r}, got {_short(doc.get('format'))}")
    out = dict(doc)
    out["structure"] = _check_structure(c, doc)
    out["settings"] = _check_settings(c, doc)
    return out


def validate_run(
    doc: Any, source: str | Path = "run file", yaw_of: Callable[[np.ndarray], Any] | None = None
) -> dict[str, Any]:
    """A mocpp-run/1 document checked for everything consumers use; returns a normalised copy.

    Normalised: `planner` always an object {name, params, seed} (a plain string is accepted), plan ids
    ints, `history` a list. A bad field raises MocppError `<source>: <field> ...` (one line). Given
    `yaw_of(points) -> headings`, a missing or mis-sized `yaw_deg` is recomputed instead of refused.
    """
    c = _Checker(source)
    out = _check_header(c, doc, RUN_FORMAT, "the run file")
    out["planner"] = _check_planner(c, doc)
    plans = doc.get("plans")
    if not isinstance(plans, list):
        raise c.fail('"plans"', "must be a list of plans")
    out["plans"] = [_check_plan(c, p, i, yaw_of) for i, p in enumerate(plans)]
    seen: set[int] = set()
    for i, p in enumerate(out["plans"]):
        if p["id"] in seen:
            raise c.fail(f"plans[{i}].id", f"{p['id']} is used by two plans")
        seen.add(p["id"])
    out["history"] = _check_history(c, doc)
    out["evaluations"] = c.integer(doc, "evaluations", '"evaluations"', low=0, optional=True) or 0
    c.num(doc, "runtime_s", '"runtime_s"', low=0.0, optional=True)
    c.num(doc, "hypervolume", '"hypervolume"', optional=True)
    ref = doc.get("reference_point")
    if ref is not None and (not isinstance(ref, list) or len(ref) != 2 or not all(_is_num(v) for v in ref)):
        raise c.fail('"reference_point"', "must be null or two finite numbers")
    cancelled = doc.get("cancelled", False)
    if not isinstance(cancelled, bool):
        raise c.fail('"cancelled"', "must be true or false")
    grid = doc.get("grid")
    if grid is not None and not isinstance(grid, dict):
        raise c.fail('"grid"', "must be an object")
    return out


def read_run_file(path: str | Path, yaw_of: Callable[[np.ndarray], Any] | None = None) -> dict[str, Any]:
    """read_json + validate_run: a run file every consumer can use, or one MocppError line."""
    return validate_run(read_json(path, "run file"), path, yaw_of)


def validate_plan_file(doc: Any, source: str | Path = "plan file") -> dict[str, Any]:
    """A mocpp-plan/1 document checked (format, structure, settings, scores, waypoints, edges)."""
    c = _Checker(source)
    out = _check_header(c, doc, PLAN_FORMAT, "the plan file")
    planner = doc.get("planner")
    if isinstance(planner, dict):
        planner = planner.get("name")
    out["planner"] = planner if isinstance(planner, str) else "unknown"
    c.num(doc, "coverage_score", '"coverage_score"', 0.0, 1.0)
    c.num(doc, "energy", '"energy"', low=0.0)
    c.integer(doc, "collisions", '"collisions"', low=0)
    pts = c.points(doc.get("waypoints"), "waypoints")
    edges = doc.get("edges")
    if not isinstance(edges, list) or len(edges) != len(pts) - 1:
        raise c.fail('"edges"', f"must list {len(pts) - 1} edges (one per pair of waypoints)")
    for i, e in enumerate(edges):
        if not isinstance(e, dict):
            raise c.fail(f"edges[{i}]", "must be an object")
        c.num(e, "yaw_deg", f"edges[{i}].yaw_deg")
    return out


def read_plan_file(path: str | Path) -> dict[str, Any]:
    """read_json + validate_plan_file."""
    return validate_plan_file(read_json(path, "plan file"), path)


def now_iso() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _r(x: float, nd: int = 6) -> float:
    return round(float(x), nd)


def plan_points(problem, plan: dict[str, Any]) -> np.ndarray:
    """A run-file plan's positions, exactly as the run scored them: its grid points when its IDs are
    this grid's (files before full-precision waypoints rounded them to 0.1 mm, and at a grazing view
    that moved a SSIV plan's coverage score by 0.005), else the recorded positions."""
    pts = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 3)
    ids = plan.get("waypoint_ids")
    if ids is not None and len(ids) == len(pts) and all(0 <= int(i) < problem.grid.count for i in ids):
        grid_pts = problem.grid.points[np.asarray(ids, dtype=np.int64)]
        if np.allclose(grid_pts, pts, atol=1e-3):
            return grid_pts
    return pts


def plan_to_dict(problem, record, plan_id: int, nondominated: bool) -> dict[str, Any]:
    """A plan as a run file holds it. Waypoints at full precision (JSON floats round-trip exactly):
    scoring them again gives the recorded scores, which 0.1 mm rounding did not always do."""
    pts = np.asarray(record.waypoints, dtype=float)
    return {
        "id": plan_id,
        "nondominated": bool(nondominated),
        "coverage_score": _r(record.coverage_score),
        "energy": _r(record.energy),
        "collisions": int(record.collisions),
        "waypoint_ids": None if record.waypoint_ids is None else [int(i) for i in record.waypoint_ids],
        "waypoints": pts.tolist(),
        "yaw_deg": [_r(v, 3) for v in problem.yaw_degrees(pts)],
    }


def run_to_dict(
    problem,
    result,
    reference_point: tuple[float, float] | None = None,
    hypervolume: float | None = None,
    created: str | None = None,
) -> dict[str, Any]:
    """The run file for a (possibly partial) PlannerResult."""
    nd = result.nondominated()
    return {
        "format": RUN_FORMAT,
        "created": created or now_iso(),
        "software": dict(provenance.software()),  # the code that made it (a report lists the commits)
        "structure": problem.structure.describe(),
        "settings": problem.settings.to_dict(),
        "planner": {"name": result.planner, "params": _jsonable(result.params), "seed": result.seed},
        "grid": {"count": problem.grid.count, "wp_interval": _r(problem.grid.spacing)},
        "evaluations": int(result.evaluations),
        "runtime_s": _r(result.runtime_s, 3),
        "cancelled": bool(result.cancelled),
        "reference_point": None if reference_point is None else [_r(v) for v in reference_point],
        "hypervolume": None if hypervolume is None else _r(hypervolume),
        "plans": [plan_to_dict(problem, p, i, nd[i]) for i, p in enumerate(result.plans)],
        "history": [h.to_dict() for h in result.history],
        "extra": _jsonable(result.extra),
    }


def plan_file(run_or_problem: dict[str, Any], plan: dict[str, Any], planner: str) -> dict[str, Any]:
    """A mocpp-plan/1 document for one plan of a run file."""
    pts = np.asarray(plan["waypoints"], dtype=float).reshape(-1, 3)
    lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    yaw = plan.get("yaw_deg") or [0.0] * len(lengths)
    return {
        "format": PLAN_FORMAT,
        "frame": "structure mesh coordinates, metres, z up",
        "structure": run_or_problem["structure"],
        "settings": run_or_problem["settings"],
        "planner": planner,
        "coverage_score": plan["coverage_score"],
        "coverage": _r(1.0 - plan["coverage_score"]),
        "energy": plan["energy"],
        "collisions": plan["collisions"],
        "waypoints": [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2])} for p in pts],
        "edges": [
            {"from": i, "to": i + 1, "yaw_deg": _r(yaw[i], 3), "length_m": _r(lengths[i], 4)}
            for i in range(len(lengths))
        ],
    }


def waypoints_from_json(data: dict[str, Any], source: str = "plan") -> np.ndarray:
    """(N, 3) positions from a plan file or any object with "waypoints" as [x,y,z] or {x,y,z}.

    Every coordinate must be a finite JSON number within MAX_COORD of the origin (no strings, no
    booleans); anything else is one MocppError line naming the waypoint.
    """
    if not isinstance(data, dict):
        raise MocppError(f'{show_path(source)}: must be a JSON object with "waypoints"')
    if not isinstance(data.get("waypoints"), list) or len(data["waypoints"]) < 2:
        raise MocppError(f'{show_path(source)}: needs "waypoints" with at least two [x, y, z] positions')
    return _Checker(source).points(data["waypoints"], "waypoints")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


class SessionStore:
    """The sessions folder: one `<id>/run.json` per run, updated atomically while it runs.

    Only folders whose names the server can open are sessions (SESSION_ID: no spaces, no leading dot,
    no ".."), and never through a symlink or to a run.json resolving outside the folder.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._checked: dict[str, tuple[tuple[int, int], str | None]] = {}

    def new_id(self, planner: str) -> str:
        safe = re.sub(r"[^A-Za-z0-9_-]", "_", planner)[:40] or "run"
        return f"{time.strftime('%Y%m%d-%H%M%S')}-{safe}-{uuid.uuid4().hex[:6]}"

    @staticmethod
    def valid_id(session_id: Any) -> bool:
        return isinstance(session_id, str) and bool(SESSION_ID.match(session_id)) and ".." not in session_id

    def _contained(self, path: Path) -> bool:
        try:
            root = self.root.resolve()
            return path.resolve().is_relative_to(root) and path.resolve() != root
        except (OSError, RuntimeError):
            return False

    def path(self, session_id: str) -> Path:
        """The run file of a session; the id is checked so it can never escape the folder."""
        if not self.valid_id(session_id):
            raise MocppError(f"invalid session id {show_path(repr(session_id))}")
        folder = self.root / session_id
        run = folder / "run.json"
        if folder.is_symlink() or run.is_symlink() and not self._contained(run):
            raise MocppError(f"session {session_id}: is a link out of the sessions folder; not opened")
        if not self._contained(run):
            raise MocppError(f"session {session_id}: outside the sessions folder; not opened")
        return run

    def check_writable(self) -> None:
        """Refuse (MocppError) a sessions location that cannot hold session folders."""
        check_output_dir(self.root, "--sessions")

    def save(self, session_id: str, run: dict[str, Any]) -> Path:
        path = self.path(session_id)
        write_json_atomic(path, run)
        return path

    def load(self, session_id: str) -> dict[str, Any]:
        """The session's run file, validated (validate_run): one MocppError line if it is bad."""
        path = self.path(session_id)
        if path.exists() and not path.is_file():
            raise MocppError(f"session {session_id}: run.json is not a file")
        return validate_run(read_json(path, "run file"), f"session {session_id}")

    def list(self) -> list[str]:
        """Session ids (newest first) the server can open: safe names, real folders, a run.json."""
        if not self.root.is_dir():
            return []
        ids = []
        try:
            entries = list(os.scandir(self.root))
        except OSError:
            return []
        for entry in entries:
            name = entry.name
            if not self.valid_id(name):
                continue
            try:
                if entry.is_symlink() or not entry.is_dir(follow_symlinks=False):
                    continue
                run = Path(entry.path) / "run.json"
                if run.is_symlink() or not run.is_file() or not self._contained(run):
                    continue
            except OSError:
                continue
            ids.append(name)
        return sorted(ids, reverse=True)

    def check(self, session_id: str) -> str | None:
        """None when the session's run file validates, else the one-line reason (cached by mtime)."""
        try:
            path = self.path(session_id)
            st = path.stat()
        except (MocppError, OSError) as exc:
            return str(exc)
        key = (st.st_mtime_ns, st.st_size)
        cached = self._checked.get(session_id)
        if cached is not None and cached[0] == key:
            return cached[1]
        try:
            self.load(session_id)
            error = None
        except MocppError as exc:
            error = str(exc)
        self._checked[session_id] = (key, error)
        return error

    def list_checked(self) -> list[tuple[str, str | None]]:
        """Every listed session with None (valid) or the reason its run file does not validate."""
        return [(sid, self.check(sid)) for sid in self.list()]

    def list_valid(self) -> list[str]:
        """The listed sessions whose run files validate; one corrupt file never breaks a listing."""
        return [sid for sid, error in self.list_checked() if error is None]
