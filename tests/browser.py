"""A page rendered in headless Chromium (Debian's package), driven over the DevTools protocol.

:func:`render` loads a file, waits for its load event and returns a screenshot (PNG bytes), each
image's load state and every console error, uncaught exception and failed load the page produced.
Flags as known to work on these machines: no sandbox (root), no GPU, no background networking (a
closed network refuses Chromium's own connections), a fresh profile.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--remote-debugging-port=0", "--window-size=1280,2000", "about:blank"]


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass
class Rendered:
    screenshot: bytes
    images: list[dict]  # {"src": first 40 characters, "complete": bool, "width": natural width}
    errors: list[str] = field(default_factory=list)  # console errors, exceptions, failed loads


def render(page: Path, timeout_s: float = 60.0) -> Rendered:
    from websockets.sync.client import connect

    # Chromium's helper processes can still be writing the profile when the browser is killed
    # (seen once: "Directory not empty: 'Default'" on cleanup), so the whole process group is
    # killed, and a file one of them writes after that does not fail the test.
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen([chromium(), *FLAGS, f"--user-data-dir={profile}"], stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            port = _devtools_port(proc, timeout_s)
            targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=timeout_s))
            url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
            with connect(url, max_size=None, open_timeout=timeout_s) as ws:
                return _drive(ws, page, timeout_s)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _devtools_port(proc: subprocess.Popen, timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        match = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
        if match:
            return int(match.group(1))
        if not line and proc.poll() is not None:
            break
    raise RuntimeError("headless Chromium did not open its DevTools port")


def _drive(ws, page: Path, timeout_s: float) -> Rendered:
    ids = iter(range(1, 10**6))
    errors: list[str] = []
    loaded = False

    def send(method: str, **params):
        nonlocal loaded
        mid = next(ids)
        ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            msg = json.loads(ws.recv(timeout=timeout_s))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            note(msg)

    def note(msg: dict):
        nonlocal loaded
        method, params = msg.get("method"), msg.get("params", {})
        if method == "Page.loadEventFired":
            loaded = True
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            errors.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            errors.append("exception: " + params["exceptionDetails"].get("text", ""))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            errors.append("log: " + params["entry"].get("text", ""))
        elif method == "Network.loadingFailed":
            errors.append("failed load: " + params.get("errorText", ""))

    for domain in ("Page", "Runtime", "Log", "Network"):
        send(f"{domain}.enable")
    send("Page.navigate", url=page.resolve().as_uri())
    deadline = time.monotonic() + timeout_s
    while not loaded and time.monotonic() < deadline:
        note(json.loads(ws.recv(timeout=timeout_s)))
    if not loaded:
        raise RuntimeError(f"{page} did not finish loading in {timeout_s} s")
    images = send("Runtime.evaluate", returnByValue=True, expression=(
        "Array.from(document.images).map(i => ({src: i.src.slice(0, 40), complete: i.complete, width: i.naturalWidth}))"
    ))["result"]["value"]
    height = send("Runtime.evaluate", returnByValue=True,
                  expression="document.documentElement.scrollHeight")["result"]["value"]
    shot = send("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                clip={"x": 0, "y": 0, "width": 1280, "height": min(int(height), 6000), "scale": 1})
    return Rendered(base64.b64decode(shot["data"]), images, errors)
