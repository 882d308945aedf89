"""One module per `bubblebox-ctrl` subcommand (registered in `bubblebox_ctrl.cli.COMMANDS`)."""
