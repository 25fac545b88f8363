"""Where locally built files live (the eebench cache) and how they are built safely.

    >>> import os
    >>> from eebench.policies.local_files import eebench_home
    >>> before = os.environ.get("EEBENCH_HOME")
    >>> os.environ["EEBENCH_HOME"] = "/tmp/eebench-doc"; str(eebench_home())
    '/tmp/eebench-doc'
    >>> _ = os.environ.pop("EEBENCH_HOME") if before is None else os.environ.update(EEBENCH_HOME=before)
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


def eebench_home() -> Path:
    """The eebench cache: ``$EEBENCH_HOME``, default ``~/.cache/eebench``."""
    return Path(os.environ.get("EEBENCH_HOME", Path.home() / ".cache" / "eebench"))


@contextlib.contextmanager
def building_directory(target: Path):
    """Build a directory in a temporary sibling and rename it to ``target`` when the block succeeds.

    Concurrent builders (test workers, eval processes) never see a half-written directory; the
    one that loses the rename race keeps the winner's copy.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}-"))
    try:
        yield tmp
        try:
            tmp.rename(target)
        except OSError:  # another process built it first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# Training text for the local tokenizers: task sentences of the benchmarks plus robot vocabulary.
CORPUS = """
Reach the goal. Push the puck to the goal. Pick and place the puck to the goal. Open the door.
Open the drawer. Close the drawer. Press the button from the top. Insert the peg sideways.
Open the window. Close the window. Open the door by rotating. Press the coffee button.
Pull the coffee cup. Push the coffee cup. Sweep the puck into the hole. Hammer the nail.
Slide the plate into the cabinet. Press the handle down. Pick the bin and place it.
Put the basketball in the hoop. Assemble the nut onto the peg. Disassemble the nut.
Pick up the black bowl between the plate and the ramekin and place it on the plate.
Put the bowl on the stove. Open the top drawer and put the bowl inside. Turn on the stove.
Put the cream cheese in the bowl. Put both the alphabet soup and the tomato sauce in the basket.
Pick up the ketchup and place it in the basket. Put the wine bottle on top of the cabinet.
left right up down front back top bottom red green blue black white wooden small large robot arm
gripper grasp lift place move rotate turn slide stack table shelf cabinet microwave mug plate
"""
