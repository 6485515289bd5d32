"""``python -m llama_cpp.server --model M --host H --port P [--key value ...]``: an OpenAI-compatible stand-in.

GET /v1/models answers once the (optional) ``STAND_IN_DELAY_S`` has passed; POST /v1/chat/completions answers
``STAND_IN_ANSWER`` with token usage. ``STAND_IN_MODE=crash`` exits with status 3 at start; ``hang`` never
answers the health check. It writes its pid to ``STAND_IN_PIDFILE`` when set.
"""

import json
import os
import sys
import time
from http.server import BaseHTTPRequestHandler, HTTPServer


def main() -> None:
    args = dict(zip(sys.argv[1::2], sys.argv[2::2], strict=True))
    if os.environ.get("STAND_IN_PIDFILE"):
        with open(os.environ["STAND_IN_PIDFILE"], "w") as f:
            f.write(str(os.getpid()))
    mode = os.environ.get("STAND_IN_MODE", "")
    if mode == "crash":
        print("error: stand-in crashed at start", flush=True)
        sys.exit(3)
    started = time.monotonic() + float(os.environ.get("STAND_IN_DELAY_S", "0"))

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *a) -> None:
            print(fmt % a, flush=True)

        def _send(self, doc: dict) -> None:
            body = json.dumps(doc).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            if mode == "hang" or time.monotonic() < started or self.path != "/v1/models":
                self.send_error(503)
                return
            self._send({"object": "list", "data": [{"id": args["--model"], "object": "model"}]})

        def do_POST(self) -> None:
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            self._send({"id": "stand-in", "object": "chat.completion", "created": 0, "model": args["--model"],
                        "choices": [{"index": 0, "finish_reason": "stop", "message": {
                            "role": "assistant", "content": os.environ.get("STAND_IN_ANSWER", '{"v_ref": 0.2}')}}],
                        "usage": {"prompt_tokens": len(json.dumps(body["messages"])) // 4, "completion_tokens": 7,
                                  "total_tokens": len(json.dumps(body["messages"])) // 4 + 7}})

    print(f"stand-in llama server on {args['--host']}:{args['--port']}", flush=True)
    HTTPServer((args["--host"], int(args["--port"])), Handler).serve_forever()


if __name__ == "__main__":
    main()
