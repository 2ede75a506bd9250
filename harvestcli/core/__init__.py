"""Core library: records, I/O, geometry, networks, metrics. Never imports commands or typer, never prints."""
