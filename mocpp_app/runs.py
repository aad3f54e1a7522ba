"""Run files (mocpp-run/1), plan files (mocpp-plan/1) and the sessions folder; all writes atomic."""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from mocpp_app.errors import MocppError

RUN_FORMAT = "mocpp-run/1"
PLAN_FORMAT = "mocpp-plan/1"
SESSION_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,80}$")


def write_json_atomic(path: str | Path, data: Any) -> None:
    """Write JSON to a temporary file beside `path`, fsync, then rename over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, separators=(",", ":"))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_json(path: str | Path, what: str = "file") -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise MocppError(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MocppError(f"{path}: not a readable JSON {what} ({str(exc).splitlines()[0][:80]})") from None
    if not isinstance(data, dict):
        raise MocppError(f"{path}: a {what} must be a JSON object")
    return data


def now_iso() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _r(x: float, nd: int = 6) -> float:
    return round(float(x), nd)


def plan_to_dict(problem, record, plan_id: int, nondominated: bool) -> dict[str, Any]:
    pts = np.asarray(record.waypoints, dtype=float)
    return {
        "id": plan_id,
        "nondominated": bool(nondominated),
        "coverage_score": _r(record.coverage_score),
        "energy": _r(record.energy),
        "collisions": int(record.collisions),
        "waypoint_ids": None if record.waypoint_ids is None else [int(i) for i in record.waypoint_ids],
        "waypoints": [[_r(v, 4) for v in p] for p in pts],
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
        "waypoints": [{"x": _r(p[0], 4), "y": _r(p[1], 4), "z": _r(p[2], 4)} for p in pts],
        "edges": [
            {"from": i, "to": i + 1, "yaw_deg": _r(yaw[i], 3), "length_m": _r(lengths[i], 4)}
            for i in range(len(lengths))
        ],
    }


def waypoints_from_json(data: dict[str, Any], source: str = "plan") -> np.ndarray:
    """(N, 3) positions from a plan file or any object with "waypoints" as [x,y,z] or {x,y,z}."""
    wps = data.get("waypoints")
    if not isinstance(wps, list) or len(wps) < 2:
        raise MocppError(f'{source}: needs "waypoints" with at least two [x, y, z] positions')
    try:
        pts = [[w["x"], w["y"], w["z"]] if isinstance(w, dict) else list(w) for w in wps]
        arr = np.asarray(pts, dtype=float)
    except (KeyError, TypeError, ValueError):
        raise MocppError(f'{source}: every waypoint must be [x, y, z] or {{"x", "y", "z"}}') from None
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.isfinite(arr).all():
        raise MocppError(f"{source}: every waypoint must be three finite numbers")
    return arr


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
    """The sessions folder: one `<id>/run.json` per run, updated atomically while it runs."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def new_id(self, planner: str) -> str:
        return f"{time.strftime('%Y%m%d-%H%M%S')}-{planner}-{uuid.uuid4().hex[:6]}"

    def path(self, session_id: str) -> Path:
        """The run file of a session; the id is checked so it can never escape the folder."""
        if not SESSION_ID.match(session_id) or ".." in session_id:
            raise MocppError(f"invalid session id {session_id!r}")
        return self.root / session_id / "run.json"

    def save(self, session_id: str, run: dict[str, Any]) -> Path:
        path = self.path(session_id)
        write_json_atomic(path, run)
        return path

    def load(self, session_id: str) -> dict[str, Any]:
        return read_json(self.path(session_id), "run file")

    def list(self) -> list[str]:
        if not self.root.is_dir():
            return []
        ids = [p.parent.name for p in self.root.glob("*/run.json")]
        return sorted(ids, reverse=True)
