"""Subcommands of the camsel CLI: thin shells around the roles pure functions."""
