"""One module per subcommand; each owns a Typer `app` with one command."""
