"""The structure state: the structure and model settings shown, their grid and reachable coverage.

Grid builds and the reachable coverage run in threads; a build token makes only the latest request's
result land. Problems are cached per (mesh as read, settings) so reruns share edge caches.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback

import numpy as np

from mocpp_app.app.words import one_line
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings


class StructureState:
    """WorkbenchState's structure, settings, grid and reachable coverage.

    Part of WorkbenchState (uses its lock, structure, settings, problem, grid_status, error,
    reachable, version, engine, workers, _problems, _build_token, _notify)."""

    def problem_for(self, structure: Structure, settings: ModelSettings) -> InspectionProblem:
        """A cached problem per (mesh, settings): reopened runs and reruns share edge caches."""
        key = (structure.geometry_key, repr(sorted(settings.to_dict().items())))
        with self.lock:
            prob = self._problems.get(key)
            if prob is None:
                prob = InspectionProblem(structure, settings, engine=self.engine, workers=self.workers)
                self._problems[key] = prob
            return prob

    def sibling_problem(self, base: InspectionProblem, workers: int | None = None) -> InspectionProblem:
        """A problem like `base` for use on another thread: own engine, shared edge cache and grid."""
        n = self.workers if workers is None else workers
        prob = InspectionProblem(base.structure, base.settings, engine=self.engine, workers=n)
        prob.cache = base.cache
        prob.__dict__["grid"] = base.grid  # the cached_property's slot: same grid, not rebuilt
        return prob

    def set_structure(self, structure: Structure, settings: ModelSettings | None = None) -> int:
        """Switch structure (and settings); the grid is built by `build_grid` (call it off the GUI)."""
        with self.lock:
            self.structure = structure
            if settings is not None:
                self.settings = settings
            self.problem = None
            self.grid_status = "building grid"
            self.error = ""
            self._build_token += 1
            token = self._build_token
            self.version += 1
        self._notify("structure")
        return token

    def set_settings(self, settings: ModelSettings) -> int:
        with self.lock:
            self.settings = settings
            self.problem = None
            self.grid_status = "building grid"
            self._build_token += 1
            token = self._build_token
            self.version += 1
        self._notify("settings")
        return token

    def build_grid(self, token: int) -> None:
        """Build the problem's grid for the current structure/settings (slow: run in a thread).

        A newer request (token) supersedes this one; only the latest result is installed.
        """
        with self.lock:
            structure, settings = self.structure, self.settings
        if structure is None:
            return
        try:
            prob = self.problem_for(structure, settings)
            _ = prob.grid
        except Exception as exc:  # noqa: BLE001 - shown to the operator as one line
            with self.lock:
                if token == self._build_token:
                    self.grid_status = "grid failed"
                    self.error = one_line(exc)
            self._notify("error")
            return
        with self.lock:
            if token != self._build_token:
                return
            self.problem = prob
            self.grid_status = "ready"
            self.version += 1
        self._notify("grid")
        threading.Thread(target=self.compute_reachable, args=(token,), name="reachable", daemon=True).start()

    def compute_reachable(self, token: int) -> None:
        """The structure's reachable coverage (what no candidate waypoint can see), after the grid;
        slow on big meshes (cached on disk by coverage.reachable): run it in its own thread."""
        with self.lock:
            base = self.problem
            if base is None or token != self._build_token:
                return
            self.reachable = {"token": token, "status": "computing", "started": time.monotonic()}
            self.version += 1
        self._notify("reachable")
        prob = None
        try:
            from mocpp_app.coverage.reachable import reachable_coverage

            # Worker processes: moderngl holds the GIL, and one long batch in a server thread would
            # freeze the page (and every run's thread) until it is done.
            prob = self.sibling_problem(base, workers=max(2, self.workers))
            fraction, mask = reachable_coverage(prob)
            result = {"status": "ready", "fraction": float(fraction), "mask": np.asarray(mask, bool)}
        except Exception as exc:  # noqa: BLE001 - said in the page; inspection works without it
            if not isinstance(exc, MocppError):
                traceback.print_exc()
            result = {"status": "failed", "error": one_line(exc)}
        finally:
            if prob is not None:
                with contextlib.suppress(Exception):
                    prob.close()
        with self.lock:
            if token != self._build_token:
                return
            started = self.reachable.get("started", time.monotonic()) if self.reachable else time.monotonic()
            self.reachable = {"token": token, "seconds": time.monotonic() - started, **result}
            self.version += 1
        self._notify("reachable")

    def reachable_mask(self) -> np.ndarray | None:
        with self.lock:
            r = self.reachable
            if r is None or r.get("status") != "ready" or r.get("token") != self._build_token:
                return None
            return r["mask"]
