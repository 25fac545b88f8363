"""Declared sweeps (``eebench sweep SPEC``): an experiment written down once as a TOML file or a
built-in name, planned into units (task, budget, mode, block of episodes), run on a backend (this
process, local worker processes, or a Ray cluster) and stored episode by episode, resumably.

    >>> from eebench.sweep.spec import builtin_names
    >>> "paper-metaworld-heatmap" in builtin_names()
    True
"""
