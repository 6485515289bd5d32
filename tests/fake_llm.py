"""A fake LLM server on 127.0.0.1 speaking DashScope's and the OpenAI chat-completions protocols.

Each request takes the next scripted behaviour (``script``), else ``default``:
``("ok", content)``, ``("status", http, code, message)`` (``("status", 429, code, message, retry_after)``
adds a Retry-After header), ``("sleep", seconds, content)``, ``("raw", body)`` (a malformed body),
``("trickle", bytes_per_second, content)`` (the answer a byte at a time) and ``("echo",)`` (an answer
quoting the request's Authorization header). ``content`` may be a callable of the request's messages.
Every request is kept in ``requests`` (path, headers, body) for assertions.

``/v1/completions`` answers as llama.cpp's server does a scoring request (one token decoded, its option
forced by ``logit_bias``, ``logprobs``): the token is the biased one and its log-probability
``scorer(prompt, token)``; a ``tokens`` entry maps an option to what is decoded instead (a model for which it
is not one token).
"""

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

DASHSCOPE_PATH = "/api/v1/services/aigc/text-generation/generation"
OPENAI_PATH = "/v1/chat/completions"
COMPLETIONS_PATH = "/v1/completions"


def default_scorer(prompt: str, token: str) -> float:
    return -1.0 if token == "default" else -3.0


class FakeLlm:
    def __init__(self, default=("ok", '{"v_ref": 0.2}')):
        self.script: list[tuple] = []
        self.default = default
        self.requests: list[dict] = []
        self.scorer, self.tokens = default_scorer, {}
        self._lock = threading.Lock()
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with fake._lock:
                    headers = {k.lower(): v for k, v in self.headers.items()}
                    fake.requests.append({"path": self.path, "headers": headers, "body": body})
                    behaviour = fake.script.pop(0) if fake.script else fake.default
                if behaviour[0] == "echo":
                    behaviour = ("ok", f'{{"v_ref": 0.2}} seen: {headers.get("authorization", "")}')
                fake._answer(self, behaviour, body)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def dashscope_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api/v1"

    @property
    def openai_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def __enter__(self) -> "FakeLlm":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def _answer(self, handler: BaseHTTPRequestHandler, behaviour: tuple, body: dict) -> None:
        kind = behaviour[0]
        if handler.path.endswith(COMPLETIONS_PATH) and kind == "ok":
            return self._send(handler, 200, json.dumps(self._scored(body)).encode())
        openai = handler.path.endswith("/chat/completions")
        messages = body["messages"] if openai else body["input"]["messages"]
        if kind == "sleep":
            time.sleep(behaviour[1])
            kind, behaviour = "ok", ("ok", behaviour[2])
        if kind == "raw":
            return self._send(handler, 200, behaviour[1].encode())
        if kind == "status":
            _, status, code, message, *retry_after = behaviour
            err = ({"error": {"message": message, "type": code, "code": code}} if openai
                   else {"request_id": "fake-req", "code": code, "message": message})
            return self._send(handler, status, json.dumps(err).encode(),
                              {"Retry-After": str(retry_after[0])} if retry_after else {})
        if kind == "trickle":
            return self._trickle(handler, behaviour[1], json.dumps(self._document(openai, body, messages,
                                                                                  behaviour[2])).encode())
        self._send(handler, 200, json.dumps(self._document(openai, body, messages, behaviour[1])).encode())

    def _scored(self, body: dict) -> dict:
        (forced,) = body["logit_bias"]
        token = self.tokens.get(forced, forced)
        logprobs = {"tokens": [token], "text_offset": [len(body["prompt"])], "top_logprobs": [{token: -0.1}],
                    "token_logprobs": [self.scorer(body["prompt"], token)]}
        return {"id": "fake-c", "object": "text_completion", "created": 0, "model": body["model"],
                "choices": [{"index": 0, "text": token, "logprobs": logprobs, "finish_reason": "length"}],
                "usage": {"prompt_tokens": len(body["prompt"]) // 4, "completion_tokens": 1,
                          "total_tokens": len(body["prompt"]) // 4 + 1}}

    @staticmethod
    def _document(openai: bool, body: dict, messages: list, content) -> dict:
        content = content(messages) if callable(content) else content
        if openai:
            return {"id": "fake-1", "object": "chat.completion", "created": 0, "model": body["model"],
                    "choices": [{"index": 0, "finish_reason": "stop",
                                 "message": {"role": "assistant", "content": content}}],
                    "usage": {"prompt_tokens": 100, "completion_tokens": 10, "total_tokens": 110}}
        return {"request_id": "fake-req", "output": {"choices": [{"finish_reason": "stop", "message": {
            "role": "assistant", "content": content}}]},
            "usage": {"input_tokens": 100, "output_tokens": 10, "total_tokens": 110}}

    @staticmethod
    def _send(handler: BaseHTTPRequestHandler, status: int, payload: bytes, headers: dict | None = None) -> None:
        try:
            handler.send_response(status)
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Content-Length", str(len(payload)))
            for name, value in (headers or {}).items():
                handler.send_header(name, value)
            handler.end_headers()
            handler.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):  # the client timed out and left
            pass

    @staticmethod
    def _trickle(handler: BaseHTTPRequestHandler, per_second: float, payload: bytes) -> None:
        """The whole answer, one byte every 1/``per_second`` s, for at most 60 s (the test's client left)."""
        try:
            handler.send_response(200)
            handler.send_header("Content-Type", "application/json")
            handler.send_header("Content-Length", str(len(payload)))
            handler.end_headers()
            handler.wfile.flush()
            stop = time.monotonic() + 60
            for byte in payload:
                if time.monotonic() > stop:
                    return
                handler.wfile.write(bytes([byte]))
                handler.wfile.flush()
                time.sleep(1 / per_second)
        except (BrokenPipeError, ConnectionResetError):
            pass
