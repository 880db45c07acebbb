"""Command line: ``knee3d sensitivity`` (placeholder: not yet implemented)."""


def register(sub) -> None:
    """Add the ``sensitivity`` sub-command to the knee3d argument parser's sub-parsers ``sub``."""
