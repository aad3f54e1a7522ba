"""`mocpp report DIR`: statistics, attainment surfaces and figures of an experiment, as HTML + JSON."""

from __future__ import annotations

import math
from pathlib import Path

from mocpp_app.commands.common import check_output_path, note
from mocpp_app.errors import MocppError
from mocpp_app.runs import show_path


def register(sub) -> None:
    p = sub.add_parser(
        "report",
        help="summarise an experiment folder: report.html and summary.json",
        description=(
            "Reads DIR/experiment.json and DIR/runs/<treatment>/<i>.json; writes DIR/summary.json and "
            "an HTML report with plotly figures (self-contained, plotly.js embedded once). Further "
            "folders (MORE) are later phases of the same experiment, e.g. treatments run after a "
            "parameter change: same structure, settings and reference point (other settings with "
            "--reference-point), each treatment in one folder; their runs are reported with DIR's, and "
            "the outputs still go to DIR."
        ),
    )
    p.add_argument("dir", metavar="DIR", help="a folder made by `mocpp experiment`")
    p.add_argument("more", metavar="MORE", nargs="*", help="folders of later phases, reported with DIR")
    p.add_argument("--out", metavar="HTML", help="report file (default DIR/report.html)")
    p.add_argument(
        "--compare",
        metavar="A,B",
        help="the two treatments whose EAFs are differenced (default nsga2-seeded,nsga2 when present)",
    )
    p.add_argument(
        "--reference-point",
        metavar="C,E",
        help="one hypervolume reference point (coverage score, energy) for every run, instead of the"
        " experiment's; lets MORE hold the same treatments under other model settings (a denser grid):"
        " they are named with the settings they change, e.g. nsga2-seeded{volume_scaling=2000}",
    )
    p.add_argument("--markdown", metavar="MD", help="also write the report's tables as Markdown to MD")
    p.add_argument("--no-png", action="store_true", help="skip PNG export even when kaleido is installed")
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run, out_lock=False)


def reference_point_arg(text: str) -> tuple[float, float]:
    """--reference-point C,E: two finite numbers above 0 (a coverage score and an energy)."""
    try:
        c, e = (float(p) for p in text.split(","))
    except ValueError:
        what = "two numbers C,E (coverage score, energy)"
        raise MocppError(f"--reference-point must be {what}, got {text!r}") from None
    if not (math.isfinite(c) and math.isfinite(e)) or c <= 0 or e <= 0:
        raise MocppError(f"--reference-point must be two finite numbers above 0, got {text!r}")
    return c, e


def run(args) -> int:
    from mocpp_app.analysis.experiment import split_list
    from mocpp_app.analysis.report import build_report

    folder = Path(args.dir)
    for f in (folder, *map(Path, args.more)):
        if not f.is_dir():
            raise MocppError(f"{show_path(f)}: no such experiment folder")
    check_output_path(folder / "summary.json", "DIR")  # summary.json is written there, report too
    if args.markdown:
        check_output_path(Path(args.markdown), "--markdown")
    compare = split_list(args.compare) if args.compare else None
    reference = reference_point_arg(args.reference_point) if args.reference_point else None
    summary = build_report(
        args.dir,
        args.out,
        compare,
        pngs=not args.no_png,
        markdown_path=args.markdown,
        more=args.more,
        reference=reference,
    )
    if not summary["treatments"]:
        raise MocppError(f"{show_path(folder)}: holds no finished runs to report on")
    width = max(len(n) for n in summary["treatments"])
    for name, t in summary["treatments"].items():
        lo, hi = t["hv_ci"]
        ci = f"[{lo:.4g}, {hi:.4g}]" if lo is not None else "[n/a]"
        med = t["near_complete_energy_median"]
        print(
            f"{name:<{width}}  runs {t['n_runs']:>3}  hv median {t['hv_median']:.4g} {ci}  "
            f"near-complete energy median {'none' if med is None else f'{med:.4g}'} "
            f"({t['near_complete_runs']} runs with one)  "
            f"evaluations {t['evaluations_median']:g}  runtime {t['runtime_median']:.1f} s"
        )
    tests = (("hv", summary["pairwise"]), ("near-complete energy", summary["near_complete_pairwise"]))
    for label, pairs in tests:
        for p in pairs:
            pv = "n/a" if p["p_value"] is None else f"{p['p_value']:.3g}"
            a12 = "n/a" if p["a12"] is None else f"{p['a12']:.3f}"
            lo, hi = p["median_diff_ci"]
            diff = (
                ""
                if p["median_diff"] is None
                else f", median difference {p['median_diff']:.4g} [{lo:.4g}, {hi:.4g}]"
            )
            print(f"{label} {p['a']} vs {p['b']}: Mann-Whitney p {pv}, A12 {a12} ({p['magnitude']}){diff}")
    note(args, f"wrote {summary['report']} and {args.dir.rstrip('/')}/summary.json")
    for f in summary["figures"]:
        note(args, f"wrote {f}")
    return 0
