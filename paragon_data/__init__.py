"""paragon_data: the data side of paragon.

Scenes, spatial relations, simulation and rendering, instruction synthesis, and the
``paragon-data`` command line that carries a dataset through its life. The DuckDB file in a
workspace is the single source of truth; every stage reads what the previous one stored.
"""

__version__ = "0.1.0"
