"""The managed local LLM server (llm=smollm2) with a real subprocess: start, health, answers through the
OpenAI-compatible client into the cache with the model file's SHA-256 and the runtime version, stop, a
crash, a port in use, the parent killed. Where llama-cpp-python is not installed, ``tests/stand_in``
stands in for ``python -m llama_cpp.server``; replay never starts anything."""

import hashlib
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from omegaconf import DictConfig, OmegaConf

from pipeline.adapt.clients import complete
from pipeline.adapt.completion import LlmRequest
from pipeline.adapt.gate import EditableSet, extract_edits
from pipeline.adapt.prompt import TEMPLATES, build_messages, system_message, terrain_summary
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.server import ManagedClient, port_in_use
from pipeline.adapt.specs import AdaptationSpec, LlmSpec, PromptSpec
from pipeline.errors import ConfigError
from pipeline.params import NmpcParams
from tests.conftest import REPO
from tests.test_sim import config

STAND_IN = REPO / "tests" / "stand_in"
CFG = config("controller=nmpc_adaptive", "llm=smollm2")


def alive(pid: int) -> bool:
    """Running (a zombie that nobody has reaped yet is not)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


@pytest.fixture
def model(tmp_path) -> Path:
    path = tmp_path / "tiny.gguf"
    path.write_bytes(b"GGUF stand-in weights")
    return path


@pytest.fixture
def stand_in(monkeypatch, tmp_path):
    """``python -m llama_cpp.server`` resolves to the stand-in in every child process."""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(STAND_IN), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("STAND_IN_PIDFILE", str(tmp_path / "server.pid"))
    return tmp_path / "server.pid"


def llm(tmp_path: Path, model: Path, mode: str = "record", **server) -> LlmSpec:
    return LlmSpec.from_config(llm_node(tmp_path, model, mode, **server))


def llm_node(tmp_path: Path, model: Path, mode: str = "record", **server) -> DictConfig:
    sha = hashlib.sha256(model.read_bytes()).hexdigest()
    return OmegaConf.merge(OmegaConf.to_container(CFG.llm, resolve=True),
                           {"cache": {"mode": mode, "dir": str(tmp_path / "cache"),
                                      "records": str(tmp_path / "cache" / "llm")},
                            "timeout_s": 5.0, "deadline_s": 10.0,
                            "server": {"python": sys.executable, "model_path": str(model), "sha256": sha,
                                       "startup_timeout_s": 10.0, **server}})


def request() -> LlmRequest:
    return LlmRequest("openai", str(CFG.llm.model), TEMPLATES["compact"], [{"role": "user", "content": "hi"}],
                      {"temperature": 0.0, "max_tokens": 16})


def test_start_answer_and_stop(stand_in, model, tmp_path) -> None:
    client = ManagedClient(llm(tmp_path, model), tmp_path / "job")
    pid = int(stand_in.read_text())
    try:
        assert client.server.alive() and client.server.url.startswith("http://127.0.0.1:")
        out = complete(client, request(), llm(tmp_path, model))
        assert out.text == '{"v_ref": 0.2}' and out.usage["completion_tokens"] == 7 and out.latency_s > 0
        assert out.runtime == {"model_file": "tiny.gguf", "runtime": "llama-cpp-python 0.0.0-stand-in",
                               "model_sha256": hashlib.sha256(model.read_bytes()).hexdigest(),
                               "server.n_ctx": "4096", "server.n_threads": "2", "server.chat_format": "chatml"}
        assert "--n_threads 2" in (tmp_path / "job" / "llm_server.log").read_text()
    finally:
        client.close()
    assert not client.server.alive()
    deadline = time.monotonic() + 5
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid) and not port_in_use(int(client.server.port))


def test_a_recorded_answer_carries_the_model_file_and_runtime_and_replays_without_a_server(
        stand_in, model, tmp_path) -> None:
    s = EditableSet.from_config(CFG.adapt)
    terrain = terrain_summary(np.concatenate([np.zeros(40), np.full(25, 0.15)]), 0.0625, 0.5, 0.612,
                              PromptSpec.from_config(CFG.adapt.prompt))
    args = ("Climb the step steadily.", np.array([0.5, 0.12, 0.0, 0.5, 0.0]), np.array([0.2, 0.0, 0.0]),
            np.tile([0.0, 0.12, 0.0, 0.5, 0.0, 0.2, 0.0, 0.0], (4, 1)), terrain,
            NmpcParams.from_config(CFG.controller.params))
    choices = AdaptationSpec.from_config(CFG).choices
    recorder = LanguageRegulator(llm(tmp_path, model), s, choices, 0.1, 1.0, tmp_path / "job")
    params, update = recorder.update(args[0], 1.0, 10, *args[1:])
    recorder.cache.export()
    recorder.close()
    assert update.edits == {"v_ref": 0.2} and not update.cached and update.after["v_ref"] != update.before["v_ref"]
    schema = recorder.sampling["response_format"]["schema"]
    assert set(schema["properties"]) == set(s.names) and schema["additionalProperties"] is False
    record = (tmp_path / "cache" / "llm" / f"{update.key}.json").read_text()
    assert "model_sha256" in record and "llama-cpp-python 0.0.0-stand-in" in record and '"prompt_tokens"' in record
    os.remove(stand_in)
    (tmp_path / "cache" / ".diskcache").rename(tmp_path / "old")  # only the committed record is left
    replayer = LanguageRegulator(llm(tmp_path, model, mode="replay"), s, choices, 0.1, 1.0, tmp_path / "job2")
    again, update2 = replayer.update(args[0], 1.0, 10, *args[1:])
    replayer.close()
    assert update2.cached and again == params and not stand_in.exists() and not (tmp_path / "job2").exists()


def test_the_compact_prompt_is_shorter_and_the_full_one_is_unchanged() -> None:
    s = EditableSet.from_config(CFG.adapt)
    terrain = terrain_summary(np.concatenate([np.zeros(40), np.full(25, -0.17)]), 0.0625, 0.5, 0.612,
                              PromptSpec.from_config(CFG.adapt.prompt))
    state, u = np.array([0.5, 0.12, 0.0, 0.5, 0.0]), np.array([0.2, 0.0, 0.0])
    history = np.tile([0.0, 0.12, 0.0, 0.5, 0.0, 0.2, 0.0, 0.0], (4, 1))
    p = NmpcParams.from_config(CFG.controller.params)
    system = system_message(0.1, 1.0)
    full = build_messages(system, "Descend gently.", state, u, history, terrain, p, s)
    compact = build_messages(system, "Descend gently.", state, u, history, terrain, p, s, "compact")
    assert full[0]["content"] == system and '"template_version": "nmpc-edit-v2"' in full[1]["content"]
    assert 4 * len("".join(m["content"] for m in compact)) < len("".join(m["content"] for m in full)) + 4 * 1200
    assert "descend, a -0.17 m step" in compact[1]["content"]
    assert "v_ref = 0.3  [0.05, 0.45]" in compact[1]["content"]
    assert extract_edits('{"v_ref": 0.15}', s)[0] == {"v_ref": 0.15}
    with pytest.raises(ConfigError, match=r"llm.template='tiny'"):
        build_messages(system, "x", state, u, history, terrain, p, s, "tiny")


def test_a_crash_at_start_is_one_error_with_the_log(stand_in, model, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_MODE", "crash")
    with pytest.raises(ConfigError, match=r"exited with status 3.*stand-in crashed at start"):
        ManagedClient(llm(tmp_path, model), tmp_path)


def test_a_server_that_died_between_calls_is_started_again(stand_in, model, tmp_path) -> None:
    client = ManagedClient(llm(tmp_path, model), tmp_path)
    try:
        first = int(stand_in.read_text())
        os.kill(first, signal.SIGKILL)
        client.server.proc.wait(timeout=10)
        out = complete(client, request(), llm(tmp_path, model))
        assert out.text == '{"v_ref": 0.2}' and int(stand_in.read_text()) != first and client.server.alive()
    finally:
        client.close()


def test_no_health_within_the_timeout_stops_the_server(stand_in, model, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("STAND_IN_MODE", "hang")
    with pytest.raises(ConfigError, match=r"no answer from http://127.0.0.1:.*within 1.0 s"):
        ManagedClient(llm(tmp_path, model, startup_timeout_s=1.0), tmp_path)
    pid = int(stand_in.read_text())
    time.sleep(0.2)
    assert not alive(pid)


def test_a_fixed_port_in_use_is_named(stand_in, model, tmp_path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"llm.server.port={port}: the port is in use"):
            ManagedClient(llm(tmp_path, model, port=port), tmp_path)
    assert not stand_in.exists()


def test_a_model_file_other_than_the_pinned_one_is_refused(stand_in, model, tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"llm.server.sha256: .* not the pinned 00"):
        ManagedClient(llm(tmp_path, model, sha256="00" * 32), tmp_path)


def test_without_the_runtime_recording_says_how_to_install_it(model, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("PYTHONPATH", "")
    if subprocess.run([sys.executable, "-c", "import llama_cpp"], capture_output=True).returncode == 0:
        pytest.skip("llama-cpp-python is installed here: the missing-runtime message cannot be shown")
    with pytest.raises(ConfigError, match=r"cannot import llama_cpp .*make local-llm"):
        ManagedClient(llm(tmp_path, model), tmp_path)


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_the_server_goes_with_its_parent(stand_in, model, tmp_path, how) -> None:
    """SIGTERM reaches the pipeline's handler (atexit stops the server); SIGKILL leaves no handler at all, and
    the kernel's parent-death signal stops it."""
    script = textwrap.dedent(f"""
        import signal, sys, time
        from omegaconf import OmegaConf
        from pipeline.adapt.server import ManagedClient
        from pipeline.adapt.specs import LlmSpec
        from pipeline.errors import Terminated
        def stop(*_): raise Terminated()
        signal.signal(signal.SIGTERM, stop)
        client = ManagedClient(LlmSpec.from_config(OmegaConf.load({str(tmp_path / "llm.yaml")!r})), {str(tmp_path)!r})
        print("up", flush=True)
        try:
            time.sleep(60)
        except Terminated:
            sys.exit(143)
        """)
    OmegaConf.save(llm_node(tmp_path, model), tmp_path / "llm.yaml")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert parent.stdout.readline().strip() == "up"
    pid = int(stand_in.read_text())
    assert alive(pid)
    parent.send_signal(how)
    parent.wait(timeout=20)
    deadline = time.monotonic() + 10
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid)
