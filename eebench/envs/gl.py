"""MuJoCo's GL backend when the user chose none: robosuite's convention, for Meta-World too.

MuJoCo reads ``MUJOCO_GL`` once, when it is imported, and its default (glfw) needs a display, so
on a headless machine an unset ``MUJOCO_GL`` cannot render. robosuite (LIBERO's simulator) picks
egl itself in that case; :func:`default_offscreen_gl` does the same before Meta-World imports
MuJoCo. Every process that builds envs calls it through the env module (eval workers and Ray
workers included), so each machine decides by its own display. A value the user set is never
changed: a wrong one still ends in the env module's one-line error.

    >>> import os
    >>> env = {"DISPLAY": ":0"}
    >>> default_offscreen_gl(env), env.get("MUJOCO_GL")     # a display: glfw can render
    (False, None)
    >>> env = {}
    >>> default_offscreen_gl(env), env["MUJOCO_GL"]         # headless, unset: egl
    (True, 'egl')
    >>> env = {"MUJOCO_GL": "osmesa"}
    >>> default_offscreen_gl(env), env["MUJOCO_GL"]         # set: respected
    (False, 'osmesa')
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY")


def default_offscreen_gl(environ: MutableMapping[str, str] | None = None) -> bool:
    """Set ``MUJOCO_GL=egl`` when it is unset and there is no display; True if it set it.

    Call before ``mujoco`` is imported: later, MuJoCo has chosen its backend already.
    """
    environ = os.environ if environ is None else environ
    if "MUJOCO_GL" in environ or any(environ.get(name) for name in DISPLAY_VARIABLES):
        return False
    environ["MUJOCO_GL"] = "egl"
    return True
