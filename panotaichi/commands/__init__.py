"""Subcommands of the `panotaichi` CLI, one module each (see panotaichi.cli)."""
