"""paragon: the ParaGon model (soft parsing, visual grounding, particle graph network).

It never imports the CLI; it reads placement tasks through a small documented data interface,
so it can be used from a notebook as well as from ``paragon-data``.
"""
