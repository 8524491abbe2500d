"""Jinja2 templates of the crowd tasks (HITs), shipped inside the installed package."""

from importlib import resources
from importlib.resources.abc import Traversable


def templates() -> Traversable:
    """The folder holding the HIT templates, in a checkout or an installed package."""
    return resources.files(__name__)
