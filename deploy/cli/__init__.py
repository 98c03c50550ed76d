"""The `neurotwin` command line: the Typer app is ``deploy.cli.main.app``."""
