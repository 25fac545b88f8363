"""eebench: compute allocation (V, A, D) in flow-matching VLA policies.

    >>> from eebench import Budget
    >>> Budget.parse("16,24,3")
    Budget(V=16, A=24, D=3)

Heavy modules (torch, lerobot) are imported lazily by the code that needs them, so
``import eebench`` and ``eebench --help`` stay fast.
"""

from eebench.budget import Budget
from eebench.errors import EEBenchError

__version__ = "0.1.0"
__all__ = ["Budget", "EEBenchError", "__version__"]
