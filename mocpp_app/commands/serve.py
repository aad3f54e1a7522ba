"""`mocpp serve`: the browser workbench (viser), bound to 127.0.0.1 unless --host says otherwise."""

from __future__ import annotations

from mocpp_app.commands.common import add_settings_options, note, settings_from_args


def register(sub) -> None:
    p = sub.add_parser("serve", help="open the browser workbench")
    p.add_argument(
        "--structure",
        default="sphere",
        metavar="S",
        help="bundled structure (sphere, ssiv, manifold) or a mesh file to show first (default sphere)",
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument(
        "--sessions", default="sessions", metavar="DIR", help="where runs are kept (default ./sessions)"
    )
    add_settings_options(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from mocpp_app.app.server import serve
    from mocpp_app.coverage.service import default_workers

    settings = settings_from_args(args)
    workers = args.workers or default_workers(args.engine)
    note(args, f"mocpp workbench on http://{args.host}:{args.port} (sessions in {args.sessions})")
    serve(args.structure, args.host, args.port, args.sessions, settings, args.engine, workers)
    return 0
