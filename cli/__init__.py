"""The ``sde`` command line: thin typer commands over the curation and training packages."""
