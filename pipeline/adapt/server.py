"""A managed local LLM server: ``llama_cpp.server`` (OpenAI-compatible) on 127.0.0.1, started on the first
cache miss and stopped when the regulator closes, at interpreter exit, and with its parent (Linux
``PR_SET_PDEATHSIG``), so Ctrl-C, SIGTERM or a crash never leave it running.

The calls go through the project's OpenAI-compatible client over HTTP: a recorded answer took the same
path as one from vLLM, Ollama or DashScope's compatible mode. Each record says what answered it: the
model file's SHA-256 (pinned in ``llm.server.sha256``: another file is a configuration error, since the
cache key names the model, not the file) and the runtime's version. A replay-only run never gets here.
"""

import atexit
import contextlib
import ctypes
import hashlib
import json
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from pipeline.adapt.clients import OpenAICompatibleClient
from pipeline.adapt.completion import Completion, LlmRequest
from pipeline.adapt.specs import LlmSpec, ServerSpec
from pipeline.errors import ConfigError

INSTALL_HINT = "make local-llm (builds llama-cpp-python with this CPU's flags and installs the SmolLM2 wheel)"


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent dies (Linux), and Ctrl-C's default disposition."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    with contextlib.suppress(OSError, AttributeError):  # not Linux: atexit and stop() still stop it
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_in_use(port: int) -> bool:
    """Something listens on 127.0.0.1:``port`` (SO_REUSEADDR, as a server binds: TIME_WAIT is no obstacle)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


PROBE = """\
import importlib.util, json, sys
import llama_cpp
spec = importlib.util.find_spec(sys.argv[1])  # the package's folder, without importing it
print(json.dumps({"version": llama_cpp.__version__,
                  "package_dir": list(spec.submodule_search_locations)[0] if spec else None}))
"""


def probe(server: ServerSpec) -> tuple[str, Path]:
    """(``llama-cpp-python <version>``, the model file) as the server's interpreter sees them: the model is
    ``llm.server.model_path``, or ``model_file`` inside the installed package ``model_package``."""
    python = server_python(server)
    try:
        out = subprocess.run([python, "-c", PROBE, server.model_package], capture_output=True, text=True,
                             timeout=120)
    except OSError as exc:
        raise ConfigError(f"llm.server.python={python}: cannot run it ({exc.strerror}); {INSTALL_HINT}") from exc
    if out.returncode != 0:
        raise ConfigError(f"llm.server: {python} cannot import llama_cpp (the local runtime is not installed); "
                          f"{INSTALL_HINT}")
    found = json.loads(out.stdout.strip().splitlines()[-1])
    if server.model_path:
        model = Path(server.model_path)
    elif found["package_dir"]:
        model = Path(found["package_dir"]) / server.model_file
    else:
        raise ConfigError(f"llm.server: the package {server.model_package} with {server.model_file} is not installed "
                          f"for {python}; {INSTALL_HINT}, or set llm.server.model_path")
    if not model.is_file():
        raise ConfigError(f"llm.server: no model file at {model}; {INSTALL_HINT}")
    return f"llama-cpp-python {found['version']}", model


def pinned_model(server: ServerSpec, key: str) -> tuple[str, Path, str]:
    """(runtime, the model file, its SHA-256) as ``probe`` finds them; a file that is not the one pinned in
    ``server.sha256`` is a ``ConfigError`` naming the config ``key`` that pins it."""
    runtime, model = probe(server)
    sha = sha256_of(model)
    if server.sha256 and sha != server.sha256:
        raise ConfigError(f"{key}: {model} has SHA-256 {sha}, not the pinned {server.sha256} "
                          "(another model file would answer under the same cache key's model name)")
    return runtime, model, sha


def server_python(server: ServerSpec) -> str:
    return server.python or sys.executable


class LocalServer:
    """One ``llama_cpp.server`` process: ``start`` → ``url`` → ``stop``. ``port: 0`` picks a free port (and
    retries once with another when the chosen one is taken before the server binds it); a fixed port that
    is taken is an error naming it. The server's output goes to ``log_path``."""

    def __init__(self, server: ServerSpec, log_path: Path):
        self.cfg, self.log_path = server, Path(log_path)
        self.python = server_python(server)
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def command(self, model: Path, port: int) -> list[str]:
        extra = [str(a) for key, value in self.cfg.args.items() for a in (f"--{key}", value)]
        return [self.python, "-m", self.cfg.module, "--model", str(model), "--host", "127.0.0.1",
                "--port", str(port), *extra]

    def start(self, model: Path) -> None:
        fixed = self.cfg.port
        if fixed and port_in_use(fixed):
            raise ConfigError(f"llm.server.port={fixed}: the port is in use on 127.0.0.1 (another server?); "
                              "free it or set llm.server.port=0 for a free one")
        for attempt in (1, 2):
            self.port = fixed or free_port()
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            command = self.command(model, self.port)
            with self.log_path.open("ab") as log:
                log.write(f"$ {' '.join(command)}\n".encode())
                log.flush()
                self.proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                             stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
            atexit.register(self.stop)
            problem = self._wait_healthy()
            if problem is None:
                return
            self.stop()
            if fixed or attempt == 2 or "address already in use" not in self.log_tail().lower():
                raise ConfigError(f"llm.server: {problem}; its log ({self.log_path}) ends: {self.log_tail()}")

    def _wait_healthy(self) -> str | None:
        """None once ``GET /v1/models`` answers 200, else why not (the process exited, or the timeout)."""
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        local = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # never a proxy from the environment
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return f"the server exited with status {self.proc.returncode} before it answered"
            try:
                with local.open(f"{self.url}/models", timeout=2) as rsp:
                    if rsp.status == 200:
                        json.loads(rsp.read())
                        return None
            except (urllib.error.URLError, ConnectionError, TimeoutError, ValueError):
                pass
            time.sleep(0.2)
        return f"no answer from {self.url}/models within {self.cfg.startup_timeout_s} s"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, lines: int = 4) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return " | ".join(text.strip().splitlines()[-lines:])[-600:]

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after ``stop_timeout_s``; idempotent."""
        proc, self.proc = self.proc, None
        atexit.unregister(self.stop)
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=self.cfg.stop_timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class ManagedClient:
    """The OpenAI-compatible client on a ``LocalServer`` it starts and owns (and starts again when it has died
    between calls); every completion carries the model file's SHA-256 and the runtime version."""

    provider = "openai"

    def __init__(self, llm: LlmSpec, log_dir: Path):
        server = llm.server
        if server is None:
            raise ConfigError(f"llm={llm.model}: no llm.server to start")
        runtime, model, sha = pinned_model(server, "llm.server.sha256")
        self.model = llm.model
        self.runtime = {"model_file": model.name, "model_sha256": sha, "runtime": runtime,
                        **{f"server.{k}": str(v) for k, v in server.args.items()}}
        self.server, self._llm, self._model = LocalServer(server, Path(log_dir) / "llm_server.log"), llm, model
        self._connect()

    def _connect(self) -> None:
        self.server.start(self._model)
        self._client = OpenAICompatibleClient(self._llm.at(self.server.url))

    def ready(self) -> None:
        """Before each attempt, in the caller's thread (``complete``): a server that died since the last call
        (its log says why) is started again. Never inside the attempt's own thread, which ends with the call:
        PR_SET_PDEATHSIG would stop a server started there with it."""
        if not self.server.alive():
            self._connect()

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion:
        completion = self._client(request, timeout_s)
        return Completion(completion.text, completion.returned_model, completion.finish_reason, completion.usage,
                          completion.latency_s, completion.sdk, self.runtime)

    def close(self) -> None:
        self.server.stop()
