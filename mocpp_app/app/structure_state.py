"""The structure state: the structure and model settings shown, their grid and reachable coverage.

Grid builds and the reachable coverage run in threads; a build token makes only the latest request's
result land. Problems are cached per (mesh as read, settings) so reruns share edge caches; the cache
keeps the MAX_PROBLEMS most recently used (each holds a grid, distances, a coverage engine and an
edge cache of up to 2 GiB), closing the least recently used one that nothing shows or runs on.

Runs on a mesh above the planning budget plan on a proxy (geometry/proxy.py), as `mocpp plan` does,
and their fronts are scored again on the full mesh by the runner.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback
from collections import OrderedDict

import numpy as np

from mocpp_app.app.words import one_line
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import Structure
from mocpp_app.problem import InspectionProblem
from mocpp_app.settings import ModelSettings

MAX_PROBLEMS = 4  # problems kept in the cache (least recently used ones beyond this are closed)
MAX_PROXIES = 2  # planning proxies kept (one per big mesh; a 2M-triangle mesh's proxy is ~5 MB)


class StructureState:
    """WorkbenchState's structure, settings, grid and reachable coverage.

    Part of WorkbenchState (uses its lock, structure, settings, problem, grid_status, error,
    reachable, version, engine, workers, _problems, _build_token, _notify)."""

    def problem_for(self, structure: Structure, settings: ModelSettings) -> InspectionProblem:
        """A cached problem per (mesh, settings): reopened runs and reruns share edge caches.

        The cache is bounded (MAX_PROBLEMS, least recently used out first); see _evict."""
        key = (structure.geometry_key, repr(sorted(settings.to_dict().items())))
        with self.lock:
            if not isinstance(self._problems, OrderedDict):
                self._problems = OrderedDict(self._problems)
            prob = self._problems.get(key)
            if prob is None:
                prob = InspectionProblem(structure, settings, engine=self.engine, workers=self.workers)
                self._problems[key] = prob
            self._problems.move_to_end(key)
            evicted = self._evict()
        for old in evicted:
            self._close_problem(old)
        return prob

    def _evict(self) -> list[InspectionProblem]:
        """Drop least recently used problems beyond MAX_PROBLEMS (lock held); returns them to close.

        A problem shown now (`self.problem`) or that a running run started from stays; finished
        runs that pointed at an evicted problem forget it (problem_of makes one again for the
        structure shown, and a run on another structure is not drawn anyway)."""
        limit = getattr(self, "max_problems", MAX_PROBLEMS)
        busy = {id(self.problem)} | {id(e.problem) for e in self.runs.values() if e.active}
        out = []
        for key in list(self._problems):
            if len(self._problems) <= limit:
                break
            prob = self._problems[key]
            if id(prob) in busy:
                continue
            del self._problems[key]
            for e in self.runs.values():
                if e.problem is prob:
                    e.problem = None
            out.append(prob)
        return out

    def _close_problem(self, prob: InspectionProblem) -> None:
        """Close an evicted problem, and the inspector's sibling of it on the inspector thread (which
        alone touches those). The job holds `prob`, so its id is not reused before the sibling is
        dropped, and jobs run in order, so no later inspection finds the stale sibling."""
        with contextlib.suppress(Exception):
            prob.close()

        def drop() -> None:
            sib = self._inspect_problems.pop(id(prob), None)
            if sib is not None:
                with contextlib.suppress(Exception):
                    sib.close()

        with contextlib.suppress(RuntimeError):  # the inspector is shut down: close() did it
            self._inspector.submit(drop)

    def cached_problems(self) -> int:
        with self.lock:
            return len(self._problems)

    def sibling_problem(
        self, base: InspectionProblem, workers: int | None = None, proxy: Structure | None = None
    ) -> InspectionProblem:
        """A problem like `base` for use on another thread: own engine, shared edge cache and grid.

        With `proxy` its cameras see the proxy (own edge cache: its visible sets are the proxy's
        triangles), and its full-mesh problem (`full()`, used to re-score the front) is a sibling
        of `base` sharing base's edge cache."""
        n = self.workers if workers is None else workers
        prob = InspectionProblem(base.structure, base.settings, engine=self.engine, workers=n, proxy=proxy)
        if proxy is None:
            prob.cache = base.cache
        else:
            prob._full = self.sibling_problem(base, workers)
        prob.__dict__["grid"] = base.grid  # the cached_property's slot: same grid, not rebuilt
        if "distance" in base.__dict__:
            prob.__dict__["distance"] = base.__dict__["distance"]
        return prob

    def proxy_for(self, structure: Structure) -> tuple[Structure | None, str | None]:
        """The planning proxy of `structure` and its note (None, None under the budget), made once
        per mesh (decimation takes seconds on millions of triangles) with the CLI's defaults, or
        the state's `decimate` / `no_decimate` (the same meaning as `mocpp plan`'s options)."""
        from mocpp_app.geometry.proxy import planning_proxy, proxy_target

        target = proxy_target(structure.triangles, self.decimate, self.no_decimate)
        if target is None:
            return None, None
        key = (structure.geometry_key, target)
        with self._proxy_lock:  # one decimation at a time; a second run on the mesh waits for it
            with self.lock:
                hit = self._proxies.get(key)
            if hit is None:
                hit = planning_proxy(structure, self.decimate, self.no_decimate)
                with self.lock:
                    self._proxies[key] = hit
                    while len(self._proxies) > MAX_PROXIES:
                        self._proxies.pop(next(iter(self._proxies)))
            return hit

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
            fraction, mask = reachable_coverage(
                prob, progress=lambda d, n: self._reachable_progress(token, d, n)
            )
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

    def _reachable_progress(self, token: int, done: int, total: int) -> None:
        """How far the reachable coverage is (waypoints rendered of all), for percent and time left."""
        with self.lock:
            r = self.reachable
            if r is None or r.get("token") != token or r.get("status") != "computing" or total <= 0:
                return
            r["fraction_done"] = min(1.0, done / total)
            self.version += 1

    def reachable_mask(self) -> np.ndarray | None:
        with self.lock:
            r = self.reachable
            if r is None or r.get("status") != "ready" or r.get("token") != self._build_token:
                return None
            return r["mask"]
