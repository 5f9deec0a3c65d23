"""One module per `momentba` subcommand: `add_arguments(parser)` and `run(args) -> int`."""
