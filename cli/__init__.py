"""`gtrl`, the command line on top of the library: one subcommand per module in `cli/commands/`."""
