"""Simulated benchmarks (Meta-World, LIBERO) driven through lerobot's own env classes, so a lerobot
checkpoint sees its training observations. Each module imports its simulator lazily.

    >>> from eebench.envs.metaworld import resolve_tasks
    >>> [t.name for t in resolve_tasks("reach,hard")][:3]
    ['reach-v3', 'assembly-v3', 'hand-insert-v3']
"""
