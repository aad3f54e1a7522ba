"""`mocpp serve`: the browser workbench (viser), bound to 127.0.0.1 unless --host says otherwise.

It prints the address it actually bound, with a per-launch token (`?token=...`) that the page and its
websocket must present; `--no-token` serves without one (the Origin/Host checks stay). A port that is
taken is refused (one line, exit 2) rather than silently replaced by the next one. SIGINT ends it with
130, SIGTERM and SIGHUP with 0, after stopping the runs (their run files written) and the workers.
"""

from __future__ import annotations

import sys

from mocpp_app.commands.common import add_settings_options, add_structure_option, note, settings_from_args


def register(sub) -> None:
    p = sub.add_parser("serve", help="open the browser workbench")
    add_structure_option(p, required=False)
    p.set_defaults(structure="sphere")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free port)")
    p.add_argument(
        "--sessions", default="sessions", metavar="DIR", help="where runs are kept (default ./sessions)"
    )
    p.add_argument(
        "--no-token",
        action="store_true",
        help="serve without the per-launch access token (only for trusted machines and networks)",
    )
    add_settings_options(p)
    p.add_argument("--quiet", action="store_true", help="no progress or notes on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from mocpp_app.app.server import serve
    from mocpp_app.coverage.service import default_workers
    from mocpp_app.errors import MocppError

    if not 0 <= args.port <= 65535:
        raise MocppError(f"--port must be between 0 and 65535, got {args.port}")
    if args.workers is not None and args.workers < 1:
        raise MocppError(f"--workers must be at least 1, got {args.workers}")
    from mocpp_app.coverage.about import engine_summary, warn_slow_engine_once
    from mocpp_app.geometry.structure import load_structure

    settings = settings_from_args(args)
    workers = args.workers or default_workers(args.engine)
    structure = load_structure(
        args.structure, args.units or "m", args.up_axis or "z", warn=lambda m: note(args, m)
    )

    def announce(url: str) -> None:
        # The address is the one thing `serve` must say even with --quiet: without it (and its token)
        # the workbench cannot be opened.
        print(f"mocpp workbench on {url} (sessions in {args.sessions})", file=sys.stderr, flush=True)
        note(args, engine_summary(args.engine, workers))
        warn_slow_engine_once(args.engine)

    token = None if args.no_token else "auto"
    return serve(
        structure,
        args.host,
        args.port,
        args.sessions,
        settings,
        args.engine,
        workers,
        token,
        announce,
        decimate=args.decimate,
        no_decimate=args.no_decimate,
    )
