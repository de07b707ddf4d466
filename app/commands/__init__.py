"""The subcommands of `rigcal`: each module defines COMMANDS (rigcal.app.cli.Command);
rigcal.app.cli.COMMAND_INDEX names the module of every command."""
