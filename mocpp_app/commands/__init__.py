"""One module per `mocpp` subcommand; each defines `register(subparsers)` setting `func`."""
