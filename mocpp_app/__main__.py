from mocpp_app.cli import main

raise SystemExit(main())
