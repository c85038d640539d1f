"""The ``tdterm`` command line: thin Typer commands over the :mod:`tdterm` library."""
