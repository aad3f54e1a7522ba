"""The comparison: every run on the structure shown, with hypervolumes at one common reference point."""

from __future__ import annotations

from typing import Any

import numpy as np

from mocpp_app.app.words import one_line

DEFAULT_REFERENCE = (1.01, 215.0)


class Comparison:
    """WorkbenchState's comparison table rows.

    Part of WorkbenchState (uses its lock, settings and the registry's comparable)."""

    def comparison_rows(self) -> tuple[list[dict[str, Any]], tuple[float, float]]:
        """Hypervolume (one common reference point), evaluations, runtime of each comparable run."""
        import moocore

        runs = self.comparable()
        refs = []
        for e in runs:
            ref = (e.run or {}).get("reference_point")
            if isinstance(ref, list | tuple) and len(ref) == 2 and np.isfinite(np.asarray(ref, float)).all():
                refs.append(tuple(float(v) for v in ref))
        ref = np.max(np.array(refs or [DEFAULT_REFERENCE], float), axis=0)
        rows = []
        with self.lock:
            current = self.settings.to_dict()
            for e in runs:
                try:
                    front = np.asarray(e.front, float).reshape(-1, 2)
                    front = front[np.isfinite(front).all(axis=1)]
                    inside = front[(front < ref).all(axis=1)] if len(front) else front
                    hv = float(moocore.hypervolume(inside, ref=ref)) if len(inside) else 0.0
                except (TypeError, ValueError) as exc:  # one bad entry never hides the others
                    e.error = e.error or f"cannot compare: {one_line(exc)}"
                    continue
                rows.append(
                    {
                        "key": e.key,
                        "planner": e.planner,
                        "seeded": e.params.get("seeded"),
                        "status": e.status,
                        "colour": e.colour,
                        "hypervolume": hv,
                        "evaluations": e.evaluations,
                        "runtime_s": e.elapsed_s,
                        "front": len(front),
                        "front_points": front.tolist(),
                        "best_coverage": float(front[:, 0].min()) if len(front) else None,
                        "params": dict(e.params),
                        "seed": e.seed,
                        # model settings of this run that differ from the ones shown now
                        "settings_differ": sorted(
                            k for k, v in e.settings.items() if k in current and current[k] != v
                        ),
                    }
                )
        return rows, tuple(float(x) for x in ref)
