"""One module per `gssc` sub-command. Each defines `add_parser(subparsers)` which registers the
sub-command and sets `func=run` on its parser; `clients.cli.COMMAND_MODULES` lists them explicitly."""
