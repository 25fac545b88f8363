"""Importing a lerobot-eval eval_info.json: task ids mapped back to names, seeds, idempotency."""

from __future__ import annotations

import pytest
from storedata import write_eval_info

from eebench.budget import Budget
from eebench.errors import EEBenchError
from eebench.lerobot_import import import_eval_info, resolve_task
from eebench.store import ResultsStore


def test_metaworld_ids_follow_lerobot_ordering():
    import importlib.util
    import json
    from pathlib import Path

    # lerobot's own JSON, found without importing lerobot (its env modules pull in simulators)
    pkg = Path(importlib.util.find_spec("lerobot").submodule_search_locations[0])
    cfg = json.loads((pkg / "envs" / "metaworld_config.json").read_text())["DIFFICULTY_TO_TASKS"]
    for group, tasks in cfg.items():
        for tid, name in enumerate(tasks):
            assert resolve_task("metaworld", group, tid) == (group, name)
    assert resolve_task("metaworld", "assembly-v3", 0) == ("hard", "assembly-v3")
    with pytest.raises(EEBenchError, match="task ids 0..4"):
        resolve_task("metaworld", "very_hard", 5)
    with pytest.raises(EEBenchError, match="did you mean 'medium'"):
        resolve_task("metaworld", "meduim", 0)


def test_import_eval_info(tmp_path):
    info = write_eval_info(tmp_path / "eval_info.json", [
        ("easy", 0, [True, False, True]),
        ("medium", 5, [False, False, True]),
        ("stick-push-v3", 0, [True, True, True]),
    ])
    store = ResultsStore.open(tmp_path / "s.sqlite")
    run, added, total = import_eval_info(store, info, "smolvla-metaworld", Budget(16, 16, 10))
    assert (added, total) == (9, 9)
    df = store.episodes(benchmark="metaworld").sort_values(["task", "episode"])
    assert sorted(set(df["task"])) == ["button-press-v3", "hammer-v3", "stick-push-v3"]
    assert dict(zip(df["task"], df["group"])) == {
        "button-press-v3": "easy",
        "hammer-v3": "medium",
        "stick-push-v3": "very_hard",
    }
    bp = df[df["task"] == "button-press-v3"]
    assert bp["success"].tolist() == [True, False, True] and bp["seed"].tolist() == [1000, 1001, 1002]
    assert bp["reward"].tolist() == [10.0, 1.0, 12.0]
    assert set(df["render"]) == {"faithful@480"} and set(zip(df["V"], df["A"], df["D"])) == {(16, 16, 10)}
    runs = store.runs()
    assert runs["kind"].tolist() == ["import"] and runs["status"].tolist() == ["ok"]
    # importing the same file again adds nothing
    _, again, _ = import_eval_info(store, info, "smolvla-metaworld", Budget(16, 16, 10))
    assert again == 0 and store.count("episodes") == 9


def test_import_errors(tmp_path):
    store = ResultsStore.open(tmp_path / "s.sqlite")
    with pytest.raises(EEBenchError, match="no such file"):
        import_eval_info(store, tmp_path / "nope.json", "p", Budget(16, 16, 10))
    bad = tmp_path / "bad.json"
    bad.write_text('{"overall": {}}')
    with pytest.raises(EEBenchError, match="no 'per_task' list"):
        import_eval_info(store, bad, "p", Budget(16, 16, 10))
    libero = write_eval_info(tmp_path / "libero.json", [("libero_spatial", 3, [True])])
    _, added, _ = import_eval_info(store, libero, "p", Budget(16, 16, 10))
    row = store.episodes(benchmark="libero").iloc[0]
    assert added == 1 and row["group"] == "libero_spatial"
    assert (
        row["task"] == resolve_task("libero", "libero_spatial", 3)[1]
    )  # "libero_spatial:3" without the libero package
