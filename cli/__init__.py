"""The `hyperdcm-pipe` command line (typer). Imports stay light: no torch here."""
