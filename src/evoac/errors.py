"""The error a user's bad input raises: the CLI prints its message on one line and exits 2."""


class EvoacError(ValueError):
    """Bad user input; the CLI prints its message on one line and exits 2."""
