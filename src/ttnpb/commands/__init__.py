"""One module per ``ttnpb`` subcommand (see ``ttnpb.cli.COMMAND_MODULES``)."""
