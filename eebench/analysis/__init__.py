"""The paper's analyses over the results store, one module each (pure functions over frames at the core).

* :mod:`eebench.analysis.truncation`: early exits against layer truncation (RQ3 figure);
* :mod:`eebench.analysis.kv`: the KV-cache synthesis ablation table with paired ΔSR;
* :mod:`eebench.analysis.compose`: one operating point per axis composed into a joint budget (RQ1);
* :mod:`eebench.analysis.commands`: what is missing from the store and the command that makes it.

They read the store through its query API only and never import torch at import time.
"""
