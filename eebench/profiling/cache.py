"""FLOP counts and policy shapes kept under ``$EEBENCH_HOME/cache/flops``, so a counted budget answers
without building the model (``eebench profile --device meta`` repeated, ``eebench info``).

    >>> import tempfile
    >>> from eebench.profiling.cache import CountCache, policy_key
    >>> key = policy_key("smolvla-tiny")
    >>> key["preset"], len(key["fingerprint"])
    ('smolvla-tiny', 12)
    >>> cache = CountCache(tempfile.mkdtemp())            # default: $EEBENCH_HOME/cache/flops/v1
    >>> cache.shape(key) is None                          # nothing counted there yet
    True

Two kinds of entry, one JSON file each (written to a temporary file and renamed, so a reader
never sees half of one):

* a **shape**: what a policy is without its weights: depths, attached exit depths, the full
  budget, parameter counts (base and per exit), the profiling inputs and the weights' identity.
  Keyed by the policy's declared geometry and content (a preset's fingerprint, or a checkpoint's
  ``config.json`` bytes and its identity: the hash of its weights' bytes and of what else changes its
  actions, :func:`eebench.policies.load.checkpoint_revision`; never a file's size or modification
  time, which another file can share) and the exit depths.
* a **count**: one budget's FLOPs in each convention (per phase) and its analytic count. Keyed by
  the shape's key, the inputs (prompt length), the budget, the run mode, the dtype and device type.

Every key also holds what could change a count without changing those: the versions of torch,
lerobot and transformers, and a hash of eebench's own counting and policy code
(``eebench/profiling``, ``eebench/policies``, ``phases.py``, ``mode.py``, ``budget.py``), so an
edit to the code or an upgrade is a miss, never a stale answer. A hub id is never cached (its
identity needs lerobot to resolve). ``--no-cache`` recounts and refreshes the entries. An entry
that is not what this version writes (unreadable, not JSON, JSON of another shape, a field
missing, unknown or of another type) is a miss: counted again and overwritten.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

from eebench.budget import Budget, sweep_budgets

_UNWRITABLE: set[Path] = set()  # cache folders this process was told it cannot write (noted once each)
FORMAT = 1  # of the entries; a new format is a new directory, old entries are simply never read
# the FLOP conventions a count holds (eebench.profiling.flops, and fvcore's: eebench.profiling.modules)
CONVENTIONS = ("profiler", "complete", "fvcore")
_PACKAGES = ("torch", "lerobot", "transformers")
_CODE = ("profiling", "policies", "phases.py", "mode.py", "budget.py")  # under eebench/


@functools.cache
def versions() -> dict:
    """Installed versions of the packages that build and count the model, and eebench's code hash."""
    out = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return {**out, "torch": _torch_version() or out["torch"], "eebench_code": code_hash()}


def _torch_version() -> str | None:
    """``torch.__version__`` (with its local part, e.g. ``+cu130``) read from torch/version.py, not by importing
    torch."""
    import importlib.util
    import re

    spec = importlib.util.find_spec("torch")
    for where in (spec.submodule_search_locations or []) if spec else []:
        try:
            text = (Path(where) / "version.py").read_text()
        except OSError:
            continue
        found = re.search(r"^__version__\s*(?::\s*str\s*)?=\s*['\"]([^'\"]+)['\"]", text, re.M)
        if found:
            return found.group(1)
    return None


def code_hash() -> str:
    """sha256 over eebench's counting and policy sources (names and bytes), 16 hex digits."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for part in _CODE:
        path = root / part
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def policy_key(source: str, exits: str | Path | None = None) -> dict | None:
    """The declared identity of ``source`` (and the exit depths of ``exits``), or None when it has none
    short of loading it (a hub id). Bad input fails here, in one line, as loading would."""
    from eebench.policies.exits_files import exits_weight_names, read_exits_meta
    from eebench.policies.load import CONFIG_FILE, check_checkpoint_directory, checkpoint_revision
    from eebench.policies.presets import PRESETS

    depths = None
    if exits is not None:
        meta = read_exits_meta(exits)
        exits_weight_names(exits)
        depths = {"vlm_exits": meta["vlm_exits"], "expert_exits": meta["expert_exits"]}
    if source in PRESETS:
        key = {"preset": source, "fingerprint": PRESETS[source].fingerprint()}
    else:
        path = Path(source).expanduser()
        if not path.is_dir():
            return None
        check_checkpoint_directory(path, source)
        # by content: the weights' bytes are hashed on every lookup (a size and mtime can be restored
        # on other weights); the identity is the one the stored shape's policy_id carries
        key = {"checkpoint": str(path.resolve()),
               "config_sha256": hashlib.sha256((path / CONFIG_FILE).read_bytes()).hexdigest(),
               "identity": checkpoint_revision(str(path))}
    return {**key, "exit_depths": depths}


@dataclass
class PolicyShape:
    """A policy without its weights: what ``info`` prints and ``profile`` needs beside the counts."""

    source: str
    family: str
    policy_id: str
    backbone_depth: int
    expert_depth: int
    default_steps: int
    vlm_exits: list[int]
    expert_exits: list[int]
    params: dict  # base, vlm_exits {depth: n}, expert_exits {depth: n}, added, added_percent
    inputs: dict  # the profiling inputs at batch 1, without the prompt length
    lang_tokens: int  # the default prompt length when profiling
    structure_hash: str  # what an exits checkpoint is tied to (ExitedPolicy.base_identity)
    build_s: float = 0.0  # how long building it (on the meta device) took when it was described

    @classmethod
    def of(cls, ep, build_s: float = 0.0) -> PolicyShape:
        counts = ep.parameter_counts()
        cfg = ep.policy.config
        preset = ep.loaded.preset
        return cls(
            source=ep.loaded.source, family=ep.loaded.family, policy_id=ep.policy_id(),
            backbone_depth=ep.backbone_depth, expert_depth=ep.expert_depth, default_steps=ep.full_budget.D,
            vlm_exits=ep.vlm_exits, expert_exits=ep.expert_exits,
            params={"base": counts["base"], "vlm_exits": {str(d): n for d, n in counts["vlm_exits"].items()},
                    "expert_exits": {str(d): n for d, n in counts["expert_exits"].items()},
                    "added": counts["added"], "added_percent": counts["added_percent"]},
            inputs={"batch_size": 1, "cameras": list(cfg.image_features),
                    "image_shape": [list(f.shape) for f in cfg.image_features.values()],
                    "image_size": preset.image_size if preset else list(cfg.image_features.values())[0].shape[-1],
                    "chunk_size": cfg.chunk_size, "backbone_depth": ep.backbone_depth, "expert_depth": ep.expert_depth},
            lang_tokens=ep.default_lang_tokens,
            structure_hash=ep.structure_hash(), build_s=build_s,
        )

    # the budget vocabulary of ExitedPolicy, answered from the shape
    @property
    def full_budget(self) -> Budget:
        return Budget(self.backbone_depth, self.expert_depth, self.default_steps)

    def budget(self, spec: str | Budget) -> Budget:
        budget = Budget.parse(spec) if isinstance(spec, str) else spec
        return budget.validate(self.backbone_depth, self.expert_depth, self.vlm_exits, self.expert_exits)

    def budgets(self, sweep: str = "grid") -> list[Budget]:
        return sweep_budgets(self.full_budget, self.vlm_exits, self.expert_exits, sweep)

    def parameter_counts(self) -> dict:
        """As :meth:`ExitedPolicy.parameter_counts` (integer depths)."""
        p = self.params
        return {"base": p["base"], "vlm_exits": {int(d): n for d, n in p["vlm_exits"].items()},
                "expert_exits": {int(d): n for d, n in p["expert_exits"].items()},
                "added": p["added"], "added_percent": p["added_percent"]}

    def check_exits(self, directory: str | Path) -> None:
        """Refuse an exits checkpoint made for another architecture, as ``ExitedPolicy.load_exits`` does."""
        from eebench.policies.exits_files import check_exits_base, read_exits_meta

        check_exits_base(read_exits_meta(directory), self.family, self.structure_hash, directory, self.source)


@dataclass
class Count:
    """One budget's FLOPs: per convention its total and GFLOPs per phase; the analytic count per phase."""

    totals: dict  # {convention: int} for each of CONVENTIONS
    gflops: dict  # {convention: {...}} (FlopBreakdown.gflops())
    analytic: dict | None
    count_s: float = 0.0  # how long counting it took (the cold time)
    unsupported: dict = field(default_factory=dict)  # operators fvcore cannot count -> occurrences
    source: str = field(default="counted", compare=False)  # "counted" now, or "cache"


class CountCache:
    """Shapes and counts under ``root`` (default ``$EEBENCH_HOME/cache/flops/v<FORMAT>``).

    ``read=False`` (``--no-cache``) misses every lookup but still writes what is counted, so the
    next run answers from the fresh entries.
    """

    def __init__(self, root: str | Path | None = None, read: bool = True) -> None:
        from eebench.policies.local_files import eebench_home

        self.root = Path(root) if root else eebench_home() / "cache" / "flops" / f"v{FORMAT}"
        self.read = read

    @staticmethod
    def _name(kind: str, key: dict) -> str:
        text = json.dumps({"kind": kind, "key": key, "versions": versions()}, sort_keys=True)
        return f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:24]}.json"

    def _get(self, kind: str, key: dict) -> dict | None:
        if not self.read:
            return None
        path = self.root / self._name(kind, key)
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError, RecursionError):  # absent, or unreadable: count again (and overwrite it)
            return None
        if not isinstance(entry, dict) or entry.get("key") != key or entry.get("versions") != versions():
            return None  # another shape, a hash collision, or a stray file
        value = entry.get("value")
        return value if isinstance(value, dict) else None

    def _put(self, kind: str, key: dict, value: dict) -> None:
        tmp = None
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".entry-", suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                json.dump({"format": FORMAT, "key": key, "versions": versions(), "value": value}, f)
            os.replace(tmp, self.root / self._name(kind, key))
        except OSError as err:  # a read-only home must not fail a count that succeeded: say so and go on
            import sys

            if tmp is not None:  # a full disk: no partial entry left behind
                Path(tmp).unlink(missing_ok=True)
            if self.root in _UNWRITABLE:  # said once per command, not once per entry
                return
            _UNWRITABLE.add(self.root)
            print(f"note: cannot write the FLOP-count cache in {self.root} ({err.strerror}); the count is not kept "
                  "(set EEBENCH_HOME to a writable directory)", file=sys.stderr)

    def shape(self, key: dict) -> PolicyShape | None:
        value = _fields_of(PolicyShape, self._get("shape", key))
        return None if value is None else PolicyShape(**value)

    def put_shape(self, key: dict, shape: PolicyShape) -> None:
        self._put("shape", key, asdict(shape))

    def count(self, key: dict) -> Count | None:
        value = _fields_of(Count, self._get("count", key), stored_without=("source",))
        return None if value is None else Count(**value, source="cache")

    def put_count(self, key: dict, count: Count) -> None:
        value = asdict(count)
        del value["source"]
        self._put("count", key, value)


def _fields_of(cls, value: dict | None, stored_without: tuple[str, ...] = ()) -> dict | None:
    """``value`` when it holds exactly the fields of dataclass ``cls`` an entry stores, each of its
    declared type (``int``, ``list[int]``, ``dict | None``, ...: the outer type is checked), else None.

    >>> _fields_of(Count, {"totals": {}, "gflops": {}, "analytic": None, "count_s": 1.5})["count_s"]
    1.5
    >>> _fields_of(Count, {"totals": [], "gflops": {}, "analytic": None, "count_s": 1.5}) is None
    True
    """
    import dataclasses
    import typing

    if not isinstance(value, dict):
        return None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and f.name not in stored_without}
    required = {n for n, f in fields.items()
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    if not required <= value.keys() <= fields.keys():
        return None
    return value if all(_is_a(value[n], hints[n]) for n in value) else None


def _is_a(item, hint) -> bool:
    """Is ``item`` (decoded JSON) of type ``hint``'s outer type (a bool is no number here)?"""
    import types
    import typing

    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_is_a(item, h) for h in typing.get_args(hint))
    outer = typing.get_origin(hint) or hint
    if outer is type(None):
        return item is None
    if outer is float:
        return isinstance(item, (int, float)) and not isinstance(item, bool)
    if outer is int:
        return isinstance(item, int) and not isinstance(item, bool)
    return isinstance(item, outer) if isinstance(outer, type) else True


def describe(source: str, exits: str | Path | None = None, cache: bool = True) -> PolicyShape:
    """The shape of ``source`` (with ``exits``): from the cache, else built on the meta device and kept."""
    import time

    store = CountCache(read=cache)
    key = policy_key(source, exits)
    shape = store.shape(key) if key is not None else None
    if shape is not None:
        if exits is not None:
            shape.check_exits(exits)
        return shape
    from eebench.policies.exited import ExitedPolicy

    t0 = time.perf_counter()
    ep = ExitedPolicy.load(source, exits=exits, meta=True)
    shape = PolicyShape.of(ep, build_s=time.perf_counter() - t0)
    if key is not None:
        store.put_shape(key, shape)
    return shape


def count_key(policy: dict, budget: Budget, lang_tokens: int, mode: str, dtype: str, device: str) -> dict:
    """A count's key: the policy's, the inputs, the budget, the mode, dtype and device type."""
    return {"policy": policy, "budget": budget.as_list(), "lang_tokens": lang_tokens, "batch_size": 1, "mode": mode,
            "dtype": dtype, "device_type": device.split(":")[0], "conventions": list(CONVENTIONS)}
