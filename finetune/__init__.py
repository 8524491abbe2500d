"""Training recipes (TOML) that users copy and edit, shipped inside the installed package."""

from importlib import resources
from importlib.resources.abc import Traversable


def recipes() -> Traversable:
    """The folder holding the recipes, in a checkout or an installed package."""
    return resources.files(__name__)
