from mocpp_app.cli import entry

raise SystemExit(entry())
