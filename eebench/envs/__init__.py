"""Simulated benchmarks (Meta-World, LIBERO) driven through lerobot's own env classes.

Each benchmark module imports its simulator lazily, so ``import eebench.envs`` is cheap.
"""
