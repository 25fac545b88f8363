"""Compute controllers: choose the budget (V, A, D) of each action chunk online.

    >>> from eebench.controllers import parse_controller, controller_names
    >>> controller_names()
    ['adaptive-steps', 'consistency-exit', 'router', 'static', 'task-map']

See :mod:`eebench.controllers.base` for the interface and ``docs/controllers.md`` for each rule.
"""

from eebench.controllers.base import (
    ChunkContext,
    Controller,
    FitSource,
    PerTaskController,
    controller_class,
    controller_names,
    parse_controller,
    register_controller,
)

__all__ = [
    "ChunkContext",
    "Controller",
    "FitSource",
    "PerTaskController",
    "controller_class",
    "controller_names",
    "parse_controller",
    "register_controller",
]
