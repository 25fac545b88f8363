"""Simulated benchmarks, wrapped from lerobot so a lerobot checkpoint sees its training observations.

    >>> from eebench.envs.metaworld import resolve_tasks
    >>> [t.name for t in resolve_tasks("reach,hard")][:3]
    ['reach-v3', 'assembly-v3', 'hand-insert-v3']
"""
