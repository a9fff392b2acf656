"""Offboard flight control of a multirotor's slung load under unknown wind.

The control law is the dynamic backstepping controller of "Aerial slung-load position tracking under
unknown wind forces"; equation numbers in docstrings refer to that paper.
"""

from functools import cache


@cache
def version() -> str:
    """The installed distribution's own version (a wheel's, or an editable checkout's); "0+unknown" for a source
    tree that was never installed. Looked up when asked (importlib.metadata costs a command tens of ms)."""
    from importlib import metadata

    try:
        return metadata.version("slungload")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def __getattr__(name: str) -> str:
    if name == "__version__":
        return version()
    raise AttributeError(f"module 'offboard' has no attribute {name!r}")
