"""The `navcmpo` command line: a thin typer layer over the `navcmpo` library."""
