"""``eebench serve``: a budgeted policy behind vla-eval's model-server protocol or lerobot's async inference.

    $ eebench serve --protocol vla-eval --policy smolvla-libero --vad 8,8,10
    $ eebench serve --protocol vla-eval --policy smolvla-libero --budget-map results/budget_map.json --max-batch-size 8
    $ eebench serve --protocol lerobot --policy ./ckpt --exits ./exits --controller adaptive-steps:threshold=0.1

Both bind 127.0.0.1 unless ``--host`` is given. The server runs until Ctrl-C or SIGTERM; every
harness episode (vla-eval) or robot session (lerobot) is already in the results store as a run of
its own by then, and the exit line says what was kept.
"""

from __future__ import annotations

import sys
from enum import Enum
from typing import Annotated

import typer

from eebench.cli import options
from eebench.cli.app import app

Protocol = Enum("Protocol", {"vla_eval": "vla-eval", "lerobot": "lerobot"}, type=str)
HarnessBenchmark = Enum("HarnessBenchmark", {"libero": "libero"}, type=str)


@app.command("serve")
def serve_command(
    protocol: Annotated[
        Protocol,
        typer.Option(
            "--protocol",
            help="vla-eval (vla-evaluation-harness model server, WebSocket) "
            "or lerobot (lerobot async-inference PolicyServer, gRPC).",
            show_default=False,
        ),
    ],
    policy: options.Policy = options.DEFAULT_POLICY,
    exits: options.Exits = None,
    vad: Annotated[
        str | None, typer.Option("--vad", help="Serve this budget V,A,D (default: the full budget).")
    ] = None,
    budget_map: Annotated[
        str | None, typer.Option("--budget-map", help="Serve each task its budget from `eebench best --out`.")
    ] = None,
    controller: options.Controller = None,
    mode: options.Mode = options.DEFAULT_MODE_CHOICE,
    host: Annotated[
        str, typer.Option("--host", help="Address to bind; anything but loopback exposes the server.")
    ] = "127.0.0.1",
    port: Annotated[
        int | None,
        typer.Option(
            "--port", help="Port (default: vla-eval 8000, lerobot 8080; 0 picks a free one).", min=0, max=65535
        ),
    ] = None,
    benchmark: Annotated[
        HarnessBenchmark,
        typer.Option("--benchmark", "-b", help="vla-eval: the benchmark whose observations the harness sends."),
    ] = HarnessBenchmark.libero,
    max_steps: Annotated[
        int | None,
        typer.Option(
            "--max-steps",
            help="vla-eval: the harness config's max_steps, when it sets one (default: vla-eval's per-suite limit).",
            min=1,
        ),
    ] = None,
    max_batch_size: Annotated[
        int,
        typer.Option("--max-batch-size", help="vla-eval: observations of concurrent sessions run as one batch.", min=1),
    ] = 1,
    max_wait_ms: Annotated[
        float | None,
        typer.Option(
            "--max-wait-ms",
            help="vla-eval: after a batch, how long to wait for the next to fill (vla-eval's max_wait_time; "
            "default 10 ms).",
            min=0,
            max=60_000,
        ),
    ] = None,
    task: Annotated[
        str | None,
        typer.Option("--task", help="lerobot: the task the robot does (for --budget-map and task-map controllers)."),
    ] = None,
    inference_latency: Annotated[
        float,
        typer.Option(
            "--inference-latency",
            help="lerobot: answer no sooner than this many seconds (lerobot's default 1/30).",
            min=0.0,
        ),
    ] = 1 / 30,
    max_message_mb: Annotated[
        float | None,
        typer.Option("--max-message-mb", help="Largest observation accepted, MiB (vla-eval 16, lerobot 64)."),
    ] = None,
    seed: Annotated[
        int,
        typer.Option(
            "--seed",
            help="Episode (or session) i is seeded seed + i: its noise and its stored seed.",
            callback=options._seed,
        ),
    ] = 1000,
    rename_map: Annotated[
        str | None, typer.Option("--rename-map", help="JSON map of observation keys to the policy's.")
    ] = None,
    device: options.Device = "cpu",
    results: options.Results = None,
) -> None:
    """Serve a policy at a budget, budget map or controller to vla-eval or a lerobot robot client."""
    from eebench.envs.observations import parse_rename_map
    from eebench.errors import EEBenchError, on_interrupt
    from eebench.serve import LOOPBACK, check_bindable
    from eebench.serve.policy import ServeRequest

    proto = protocol.value
    wrong = {
        "vla-eval": [("--task", task is not None), ("--inference-latency", inference_latency != 1 / 30)],
        "lerobot": [("--max-steps", max_steps is not None), ("--max-batch-size", max_batch_size != 1),
                    ("--max-wait-ms", max_wait_ms is not None)],
    }[proto]
    given = [flag for flag, set_ in wrong if set_]
    if given:
        other = "lerobot" if proto == "vla-eval" else "vla-eval"
        raise EEBenchError(f"{', '.join(given)} applies to --protocol {other}, not {proto}: drop it")
    if proto == "lerobot" and task is None and (budget_map or (controller or "").startswith("task-map")):
        raise EEBenchError("a budget map serves each task its budget: name the robot's task with --task")
    if max_message_mb is not None and not 0 < max_message_mb <= 1024:
        raise EEBenchError(f"--max-message-mb {max_message_mb:g}: give a size in (0, 1024] MiB")
    request = ServeRequest(
        policy=policy,
        exits=exits,
        vad=vad,
        budget_map=budget_map,
        controller=controller,
        mode=mode.value,
        device=device,
        seed=seed,
        results=results,
        rename_map=tuple(parse_rename_map(rename_map).items()),
    ).check()
    _check_extra(proto)
    _check_fits(request, proto, benchmark.value, task)
    check_bindable(host, (8000 if proto == "vla-eval" else 8080) if port is None else port)
    if host not in (LOOPBACK, "localhost", "::1"):
        unpickles = (
            " (lerobot's protocol is pickle: eebench admits only its classes, but anyone who reaches the port "
            "can take the robot's session)"
            if proto == "lerobot"
            else ""
        )
        print(
            f"eebench: warning: serving on {host}, not loopback: let only trusted networks reach it{unpickles}",
            file=sys.stderr,
        )

    from eebench.serve.policy import ServedPolicy

    served = ServedPolicy(request)
    say = _say
    if proto == "vla-eval":
        from eebench.serve.vlaeval import (
            DEFAULT_MAX_MESSAGE_MB,
            DEFAULT_MAX_WAIT_MS,
            DEFAULT_PORT,
            VlaEvalServer,
        )

        server = VlaEvalServer(
            served,
            benchmark=benchmark.value,
            host=host,
            port=DEFAULT_PORT if port is None else port,
            max_steps=max_steps,
            max_batch_size=max_batch_size,
            max_wait_ms=DEFAULT_MAX_WAIT_MS if max_wait_ms is None else max_wait_ms,
            max_message_mb=DEFAULT_MAX_MESSAGE_MB if max_message_mb is None else max_message_mb,
            report=say,
        )
        handle = server.start()
        where, stop = handle.url, handle.close
    else:
        from eebench.serve.lerobot_grpc import (
            DEFAULT_MAX_MESSAGE_MB,
            DEFAULT_PORT,
            LerobotServer,
        )

        server = LerobotServer(
            served,
            host=host,
            port=DEFAULT_PORT if port is None else port,
            task=task or "",
            inference_latency=inference_latency,
            max_message_mb=DEFAULT_MAX_MESSAGE_MB if max_message_mb is None else max_message_mb,
            report=say,
        ).start()
        where, stop = server.address, lambda: server.close("interrupted")
    what = served.describe()
    choice = what.get("controller") or (
        f"budget map {budget_map}" if budget_map else "budget " + ",".join(map(str, what["budget"]))
    )
    say(
        f"serving {policy} ({served.exits_id}, {served.mode}) at {choice} over {proto} on {where}; "
        f"results to {results or 'the default store'} (Ctrl-C stops)"
    )
    import threading

    resume = (
        "start `eebench serve` again and rerun the harness's missing episodes"
        if proto == "vla-eval"
        else "start `eebench serve` again and reconnect the robot client"
    )
    with on_interrupt(lambda: (server.kept(), resume)):
        try:
            while True:
                threading.Event().wait(3600)
        finally:
            stop()


def _say(line: str) -> None:
    print(f"eebench serve: {line}", file=sys.stderr, flush=True)


def _check_fits(request, protocol: str, benchmark: str, task: str | None) -> None:
    """What the protocol asks of the policy and the budget map, checked before a model is built
    (as ``eebench eval`` checks them): vla-eval's benchmark sends the policy's cameras, state and
    actions, and the map was chosen on that benchmark for this policy; lerobot's --task is in the map."""
    from eebench.errors import EEBenchError
    from eebench.select import load_budget_map

    if protocol == "vla-eval":
        from eebench.envs.registry import benchmark_spec
        from eebench.request import check_budget_map
        from eebench.serve.vlaeval import check_policy_fits

        check_policy_fits(request.policy, benchmark)
        if request.budget_map is not None:
            chosen_on = load_budget_map(request.budget_map).benchmark
            if chosen_on != benchmark:
                raise EEBenchError(
                    f"budget map {request.budget_map} was chosen on {chosen_on}, not {benchmark} (what vla-eval's "
                    f"harness runs here): serve a map made with `eebench best {benchmark} --out FILE`"
                )
            check_budget_map(request.budget_map, [], request.policy, benchmark_spec(benchmark), [], request.mode)
    elif request.budget_map is not None and task is not None:
        load_budget_map(request.budget_map).budget_for(task)


def _check_extra(protocol: str) -> None:
    """The protocol's packages are importable (before a model is loaded)."""
    import importlib.util

    from eebench.errors import EEBenchError

    needed = {"vla-eval": ("vla_eval", "websockets", "msgpack"), "lerobot": ("grpc",)}[protocol]
    missing = [m for m in needed if importlib.util.find_spec(m) is None]
    if missing:
        raise EEBenchError(
            f"--protocol {protocol} needs {', '.join(missing)}: install the serve extra (pip install -e '.[serve]')"
        )
