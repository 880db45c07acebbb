"""Command line: ``knee3d view`` (placeholder: not yet implemented)."""


def register(sub) -> None:
    """Add the ``view`` sub-command to the knee3d argument parser's sub-parsers ``sub``."""
