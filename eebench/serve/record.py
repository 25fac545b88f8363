"""Where served work lands in the results store: each harness episode, and each robot session, as a run of its own.

A served episode goes through the episode pipeline (:class:`eebench.episodes.EpisodeLog`: the
same identity, key and run lifecycle as ``eval``'s) as a run of kind ``eval`` of its own, whose
provenance names the protocol, the harness and its version; its one episode row carries the
harness's look label (``vla-eval@256``) and step limit, so reports keep harness-evaluated
episodes in a scope of their own beside native ones (``--render vla-eval`` selects them), never
mixed. A lerobot async-inference session (a robot client from ``Ready`` to the next client or
the server's stop) has no episode outcome: its run keeps the per-request timings and GFLOPs, and
its status says how it ended (``ok``, or ``interrupted`` when Ctrl-C or SIGTERM stopped the server).

Every write opens the store and closes it again, so server threads share no connection and a
killed server has lost only the episodes it had not finished. A session has no episode, so its
run is written with the store's own run API.
"""

from __future__ import annotations

import statistics
from typing import Any

from eebench.serve.policy import ServedEpisode, ServedPolicy

MAX_STORED_REQUESTS = 10_000  # per session run; the summary covers them all


def timing_summary(requests: list[dict]) -> dict:
    """Per budget run: requests, median / p10 / p90 ms, GFLOPs per request (JSON for a run's extra)."""
    from eebench.profiling.latency import percentile

    by: dict[str, list[dict]] = {}
    for r in requests:
        by.setdefault("+".join(r["budgets"]), []).append(r)
    out = {}
    for key, rows in sorted(by.items()):
        ms = [r["ms"] for r in rows]
        gf = [r["gflops"] for r in rows if r["gflops"] is not None]
        out[key] = {
            "requests": len(rows),
            "median_ms": statistics.median(ms),
            "p10_ms": percentile(ms, 10),
            "p90_ms": percentile(ms, 90),
            "gflops": gf[0] if gf and len(set(gf)) == 1 else (statistics.mean(gf) if gf else None),
        }
    return out


def store_episode(
    served: ServedPolicy,
    episode: ServedEpisode,
    *,
    benchmark: str,
    render: str,
    step_limit: int,
    success: bool,
    steps: int | None,
    provenance: dict[str, Any],
) -> int:
    """Write one finished harness episode through the episode pipeline, as a run of its own; returns the run id."""
    from eebench.envs.rollout import EpisodeResult
    from eebench.episodes import EpisodeLog, Identity, Unit
    from eebench.store import ResultsStore

    stats = episode.handle.episode_stats if episode.handle is not None else None
    who = Identity.of(served.request.policy, served.ep, benchmark, render, served.request.seed)
    unit = Unit(episode.task, episode.budget, served.mode, (episode.episode,), served.controller_spec)
    result = EpisodeResult(
        episode.task,
        episode.group,
        episode.episode,
        episode.seed,
        bool(success),
        steps=steps,
        reward=None,
        latency_ms=episode.latency_ms,
        render=render,
        chunk_calls=len(episode.requests),
        budget=episode.budget,
        report=stats.report() if stats else {"chunks": len(episode.requests)},
    )
    with ResultsStore.open(served.request.results) as store:
        log = EpisodeLog(store, who, groups={episode.task: episode.group}, limits={episode.task: step_limit})
        extra = {
            **provenance,
            **served.describe(),
            "gflops_per_chunk": episode.gflops_per_chunk(),
            "requests": episode.requests,
            "timing": timing_summary(episode.requests),
        }
        with log.recording(
            device=served.request.device, extra=extra, what=f"{episode.task} episode {episode.episode}"
        ) as rec:
            rec.record(unit, result)
    return rec.run_id


def store_session(served: ServedPolicy, requests: list[dict], *, status: str, provenance: dict[str, Any]) -> int | None:
    """Write one robot client's session (its per-request timings) as a run; None for a session with no request."""
    from eebench.store import ResultsStore

    if not requests:
        return None
    loaded = served.ep.loaded
    with ResultsStore.open(served.request.results) as store:
        run = store.start_run(
            "eval",
            policy=served.request.policy,
            policy_revision=loaded.revision,
            exits_id=served.exits_id,
            device=served.request.device,
            extra={
                **provenance,
                **served.describe(),
                "n_requests": len(requests),
                "timing": timing_summary(requests),
                "requests": requests[:MAX_STORED_REQUESTS],
                "requests_truncated": len(requests) > MAX_STORED_REQUESTS,
            },
        )
        store.finish_run(run, status)
    return run
