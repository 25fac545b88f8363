"""``python -m eebench ARGS`` as a process forked from a preloaded interpreter.

A fresh ``python -m eebench`` pays the interpreter's start and the imports of torch, transformers
and lerobot (5 to 7 s on 2 cores) before it parses its first argument. Tests that need a process of
their own (a signal sent to it, its exit status, its stdout and stderr, its children) get one here
in a fraction of that: one server process per test process imports those once (:data:`PRELOAD`)
and forks a child per call. The child is then what ``python -m eebench`` is after those imports:
its own pid, standard streams, environment, working directory and signal dispositions as a fresh
interpreter sets them (SIGINT raises KeyboardInterrupt, SIGTERM kills); it runs the ``eebench``
package's ``__main__`` and exits as an interpreter does (non-daemon threads joined, atexit run).

What it cannot be is a process whose imports are under test: ``--help`` without torch, a signal
during start-up, or an environment variable read when a preloaded module is imported
(``HF_HOME``, ``OMP_NUM_THREADS``, ...: :func:`start` refuses an environment that changes one).
Those tests run a real subprocess (:data:`helpers.CLI`).

    >>> proc = start(["--version"])  # doctest: +SKIP
    >>> proc.communicate(timeout=60)[0].startswith("eebench")  # doctest: +SKIP
    True
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# What every CLI command that builds a policy imports; not mujoco, whose MUJOCO_GL is read at import.
PRELOAD = ("eebench.cli", "torch", "transformers", "lerobot.processor", "lerobot.policies.smolvla.modeling_smolvla",
           "lerobot.policies.factory", "eebench.policies.exited")
# Environment variables a preloaded module reads when it is imported: a child cannot change them.
READ_AT_IMPORT = ("HF_", "HUGGINGFACE_", "TRANSFORMERS_", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "PYTHONPATH",
                  "PYTHONHASHSEED")


# --- the server (its own process) -----------------------------------------------------------------


def _serve(fd: int) -> None:
    import importlib
    import selectors
    import warnings

    # pyarrow (imported by lerobot) starts jemalloc's background thread, and Python warns of any
    # thread at fork; jemalloc's own fork handlers make its allocator safe in the child.
    warnings.filterwarnings("ignore", "This process .* is multi-threaded", DeprecationWarning)
    sock = socket.socket(fileno=fd)
    for name in PRELOAD:
        importlib.import_module(name)
    if "mujoco" in sys.modules:
        raise RuntimeError("a preloaded module imported mujoco: MUJOCO_GL would be this server's, not the child's")
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # only wakes the loop (set_wakeup_fd)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C on pytest reaches the children, not the server
    sock.send(json.dumps({"ready": os.getpid()}).encode())
    selector = selectors.DefaultSelector()
    selector.register(sock, selectors.EVENT_READ)
    selector.register(wake_r, selectors.EVENT_READ)
    while True:
        for key, _ in selector.select():
            if key.fileobj is sock:
                message, fds, _, _ = socket.recv_fds(sock, 1 << 20, 3)
                if not message:  # the test process is gone
                    return
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    os._exit(_child(json.loads(message), fds, (sock.fileno(), wake_r, wake_w)))
                for f in fds:
                    os.close(f)
                sock.send(json.dumps({"started": pid}).encode())
            else:
                os.read(wake_r, 4096)
                while True:
                    try:
                        pid, status = os.waitpid(-1, os.WNOHANG)
                    except ChildProcessError:
                        break
                    if pid == 0:
                        break
                    sock.send(json.dumps({"ended": pid, "returncode": os.waitstatus_to_exitcode(status)}).encode())


def _child(request: dict, fds: list[int], inherited: tuple[int, ...]) -> int:
    """In the forked child: become ``python -m eebench ARGS`` and return its exit status."""
    import atexit
    import io
    import runpy
    import traceback

    signal.set_wakeup_fd(-1)
    for fd in inherited:
        os.close(fd)
    # the dispositions a fresh interpreter starts with
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False))
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding="utf-8")
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding="utf-8", errors="backslashreplace",
                                  line_buffering=True)
    os.environ.clear()
    os.environ.update(request["env"])
    os.chdir(request["cwd"])
    sys.path[0] = request["cwd"]  # -m puts the working directory first (the server's was this folder)
    sys.argv = ["eebench", *request["args"]]  # runpy sets argv[0] to the module's file, as -m does
    code = 0
    try:
        runpy.run_module("eebench", run_name="__main__", alter_sys=True)
    except SystemExit as exit_:
        if isinstance(exit_.code, int) or exit_.code is None:
            code = exit_.code or 0
        else:
            print(exit_.code, file=sys.stderr)
            code = 1
    except KeyboardInterrupt:  # uncaught: the interpreter prints it and dies of SIGINT
        traceback.print_exc()
        sys.stderr.flush()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGINT)
    except BaseException:  # noqa: BLE001 - an uncaught exception: its traceback and status 1
        traceback.print_exc()
        code = 1
    threading._shutdown()  # what interpreter exit does: join the non-daemon threads, then atexit
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    return code


# --- the test process's side ------------------------------------------------------------------------


class _Server:
    """The server process and its socket; one per test process, started on first use."""

    def __init__(self, env: dict) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.env = dict(env)
        self.proc = subprocess.Popen([sys.executable, __file__, str(theirs.fileno())], pass_fds=[theirs.fileno()],
                                     env=self.env, cwd=ROOT, stdin=subprocess.DEVNULL)
        theirs.close()
        self.sock, self.lock, self.ended = ours, threading.Lock(), {}
        self.sock.settimeout(300)
        ready = json.loads(self.sock.recv(1 << 16))
        if "ready" not in ready:
            raise RuntimeError(f"the CLI server did not start: {ready}")

    def _read(self, timeout: float | None) -> dict | None:
        self.sock.settimeout(timeout)
        try:
            data = self.sock.recv(1 << 16)
        except (TimeoutError, BlockingIOError):
            return None
        if not data:
            raise RuntimeError(f"the CLI server died (status {self.proc.poll()})")
        message = json.loads(data)
        if "ended" in message:
            self.ended[message["ended"]] = message["returncode"]
        return message

    def fork(self, args: list[str], env: dict, cwd: str, fds: list[int]) -> int:
        with self.lock:
            socket.send_fds(self.sock, [json.dumps({"args": args, "env": env, "cwd": cwd}).encode()], fds)
            while True:
                message = self._read(300)
                if message is None:
                    raise RuntimeError("the CLI server did not fork in 300 s")
                if "started" in message:
                    return message["started"]

    def returncode(self, pid: int, timeout: float | None) -> int | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self.lock:
            while pid not in self.ended:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._read(left if left is not None else 1.0)
            return self.ended[pid]


_server: _Server | None = None


def _the_server(env: dict) -> _Server:
    global _server
    if _server is None or _server.proc.poll() is not None:
        _server = _Server(env)
    return _server


class ForkedProcess:
    """A forked ``python -m eebench ARGS``, used as :class:`subprocess.Popen` is (text mode, stdout
    and stderr piped): ``pid``, ``returncode``, ``poll``, ``wait``, ``communicate``, ``send_signal``."""

    def __init__(self, args: list[str], env: dict, cwd: str) -> None:
        self.args = [sys.executable, "-m", "eebench", *args]
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        devnull = os.open(os.devnull, os.O_RDONLY)
        self._server = _the_server(_server_env(env))  # its parent: the one that reports its exit
        try:
            self.pid = self._server.fork(args, env, cwd, [devnull, out_w, err_w])
        finally:
            for fd in (devnull, out_w, err_w):
                os.close(fd)
        self.returncode: int | None = None
        self._chunks: dict[int, list[bytes]] = {out_r: [], err_r: []}
        self._readers = [threading.Thread(target=self._drain, args=(fd,), daemon=True) for fd in (out_r, err_r)]
        for t in self._readers:
            t.start()
        self._out, self._err = out_r, err_r

    def _drain(self, fd: int) -> None:
        with os.fdopen(fd, "rb") as f:
            for chunk in iter(lambda: f.read1(1 << 16), b""):
                self._chunks[fd].append(chunk)

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._server.returncode(self.pid, 0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            self.returncode = self._server.returncode(self.pid, timeout)
            if self.returncode is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def send_signal(self, signum: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, signum)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        deadline = None if timeout is None else time.monotonic() + timeout
        self.wait(timeout)
        for t in self._readers:  # the pipes close when the child and every child of its own have ended
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                raise subprocess.TimeoutExpired(self.args, timeout)
        return tuple(b"".join(self._chunks[fd]).decode("utf-8", "replace") for fd in (self._out, self._err))


def _server_env(env: dict) -> dict:
    """The environment the server imports under: the call's, which must agree with a running
    server's on every variable read at import."""
    if _server is not None and _server.proc.poll() is None:
        changed = sorted(k for k in set(env) | set(_server.env)  # a prefix, or the whole name
                         if k.startswith(READ_AT_IMPORT) and env.get(k) != _server.env.get(k))
        if changed:
            raise ValueError(f"{', '.join(changed)} differ from the CLI server's, which read them at import: "
                             "run this command as a real subprocess (helpers.CLI)")
    return env


def start(args, env: dict | None = None, cwd: str | os.PathLike | None = None) -> ForkedProcess:
    """``python -m eebench ARGS`` forked, with ``env`` (default: this process's) and ``cwd``."""
    return ForkedProcess([str(a) for a in args], dict(os.environ if env is None else env), str(cwd or os.getcwd()))


def run(args, env: dict | None = None, cwd: str | os.PathLike | None = None,
        timeout: float | None = None) -> subprocess.CompletedProcess:
    """As ``subprocess.run([*CLI, *args], capture_output=True, text=True, ...)``, forked."""
    proc = start(args, env, cwd)
    try:
        out, err = proc.communicate(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
