"""The thin Typer layer: parse options, call the core, render output, map errors to exit codes."""
