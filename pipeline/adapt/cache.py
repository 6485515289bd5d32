"""The replayable LLM cache: every prompt/response hashed into diskcache, so runs replay offline.

Key = SHA-256 of canonical JSON (sorted keys, fixed separators, no NaN; integral numbers as ints,
numpy scalars as Python numbers) of {key schema, provider, model, prompt template version,
messages, the allow-listed sampling parameters}. Entries hold the request, the response text and
metadata (returned model, created, SDK, latency, token usage) — never keys, headers or base URLs —
and only successful, parseable answers are stored.

Modes (``llm.cache.mode``): ``replay`` never calls the client, a miss is an error naming the key;
``record`` serves hits and stores misses; ``refresh`` calls and overwrites; ``off`` calls and
stores nothing. A per-key file lock makes concurrent workers of a multirun send one request per
key; diskcache (SQLite) keeps entries whole across processes.

Two forms on disk under ``llm.cache.dir``: ``.diskcache/`` (git-ignored, fast lookups) and
``llm/<key>.json`` (committed, one reviewable JSON record per entry), imported into diskcache on
first use. ``python -m pipeline.adapt.cache list|show|verify|export|import`` moves between them.
"""

import argparse
import datetime as dt
import hashlib
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline import REPO_ROOT
from pipeline.adapt.clients import SAMPLING_KEYS, Completion, LlmRequest
from pipeline.errors import ConfigError, InputError, PipelineError

KEY_SCHEMA = 1
MODES = ("replay", "record", "refresh", "off")
# what must never be stored: credentials, headers, endpoints
_FORBIDDEN_FIELDS = {"api_key", "authorization", "headers", "base_url", "base_http_api_url"}
_SECRET = re.compile(r"\b(sk-[A-Za-z0-9_-]{12,}|Bearer\s+\S{12,})")


class CacheMiss(PipelineError):
    """Replay mode and no entry for the request."""


def instruction_line(messages: list[dict[str, str]]) -> str:
    """The prompt's instruction line (for listings and miss messages), or ''."""
    return next((ln.strip() for ln in messages[-1]["content"].splitlines() if '"instruction"' in ln), "")


def canonical(value: Any, where: str = "request") -> Any:
    """JSON-ready value with one spelling per meaning: 0 == 0.0, numpy scalars as Python numbers."""
    if hasattr(value, "item") and not isinstance(value, str | bytes):  # numpy scalar
        value = value.item()
    if isinstance(value, dict):
        return {str(k): canonical(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [canonical(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int | float):
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{where}: {value!r} is not a finite number")
        return int(number) if number.is_integer() and abs(number) < 2**53 else number
    raise TypeError(f"{where}: {type(value).__name__} is not JSON data")


def dumps(value: Any) -> str:
    return json.dumps(canonical(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def request_document(request: LlmRequest) -> dict[str, Any]:
    return {"schema": KEY_SCHEMA, "provider": request.provider, "model": request.model,
            "template_version": request.template_version, "messages": request.messages,
            "sampling": {k: request.sampling[k] for k in SAMPLING_KEYS if k in request.sampling}}


def request_key(request: LlmRequest) -> str:
    return hashlib.sha256(dumps(request_document(request)).encode()).hexdigest()


def _request_of(entry: dict) -> LlmRequest:
    r = entry["request"]
    return LlmRequest(r["provider"], r["model"], r["template_version"], r["messages"], r["sampling"])


def make_entry(request: LlmRequest, completion: Completion) -> dict[str, Any]:
    doc = request_document(request)
    return canonical({"key": request_key(request), "request": doc,
                      "response": {"text": completion.text, "returned_model": completion.returned_model,
                                   "finish_reason": completion.finish_reason, "usage": completion.usage},
                      "meta": {"created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                               "sdk": completion.sdk, "latency_s": round(completion.latency_s, 4)}})


def completion_of(entry: dict) -> Completion:
    r = entry["response"]
    return Completion(r["text"], r["returned_model"], r["finish_reason"], r["usage"],
                      float(entry["meta"]["latency_s"]), entry["meta"]["sdk"])


def problems(entry: Any, parseable: Callable[[str], bool]) -> list[str]:
    """Why an entry must not be served or committed (empty: fine)."""
    try:
        if request_key(_request_of(entry)) != entry["key"]:
            return ["its key is not the hash of its request"]
        found = []
        if not parseable(entry["response"]["text"]):
            found.append("the response holds no JSON object")
    except (KeyError, TypeError, ValueError) as exc:
        return [f"malformed entry ({type(exc).__name__}: {exc})"[:200]]

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if str(k).lower() in _FORBIDDEN_FIELDS:
                    found.append(f"forbidden field {where}.{k}")
                walk(v, f"{where}.{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}[{i}]")
        elif isinstance(node, str) and _SECRET.search(node):
            found.append(f"something like a credential in {where}")
    walk(entry, "entry")
    return found


def committed_problems(directory: Path) -> list[tuple[Path, str]]:
    """Every problem of the committed records, file by file."""
    from pipeline.adapt.gate import has_json_object

    found = []
    for path in sorted(directory.glob("*.json")) if directory.is_dir() else []:
        try:
            entry = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            found.append((path, f"not a JSON cache record ({exc})"))
            continue
        bad = problems(entry, has_json_object)
        if not bad and entry["key"] != path.stem:
            bad = ["the file name is not the entry's key"]
        found += [(path, p) for p in bad]
    return found


class LlmCache:
    def __init__(self, directory: Path, mode: str):
        if mode not in MODES:
            raise ConfigError(f"llm.cache.mode={mode!r}: one of {', '.join(MODES)}")
        import diskcache

        self.mode, self.dir = mode, Path(directory)
        self.committed = self.dir / "llm"
        self._locks = self.dir / ".diskcache" / "locks"
        self._locks.mkdir(parents=True, exist_ok=True)
        self.db = diskcache.Cache(str(self.dir / ".diskcache" / "entries"))
        if mode != "off":
            self.import_committed()

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "LlmCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def import_committed(self, overwrite: bool = False) -> int:
        """Load ``llm/<key>.json`` records missing from diskcache; a record with a problem is an error."""
        paths = sorted(self.committed.glob("*.json")) if self.committed.is_dir() else []
        todo = [p for p in paths if overwrite or p.stem not in self.db]
        if not todo:
            return 0
        bad = committed_problems(self.committed)
        if bad:
            raise InputError("; ".join(f"{path}: {problem}" for path, problem in bad[:3])
                             + " (python -m pipeline.adapt.cache verify lists all)")
        for path in todo:
            self.db.set(path.stem, dumps(json.loads(path.read_text())))
        return len(todo)

    def get(self, key: str) -> dict | None:
        raw = self.db.get(key)
        if raw is None:
            return None
        try:
            return json.loads(raw)
        except (TypeError, json.JSONDecodeError) as exc:
            raise InputError(f"{self.dir / '.diskcache'}: entry {key} is corrupt ({exc}); delete the folder "
                             "to rebuild it from llm/") from exc

    def stored_keys(self) -> list[str]:
        return sorted(self.db.iterkeys())

    def complete(self, request: LlmRequest, call: Callable[[], Completion],
                 parseable: Callable[[str], bool]) -> tuple[Completion, str, bool]:
        """(completion, key, served from the cache)."""
        key = request_key(request)
        if self.mode in ("replay", "record") and (entry := self.get(key)) is not None:
            return completion_of(entry), key, True
        if self.mode == "replay":
            raise CacheMiss(self._miss_message(key, request))
        if self.mode == "off":
            return call(), key, False
        from filelock import FileLock

        with FileLock(self._locks / f"{key}.lock"):
            if self.mode == "record" and (entry := self.get(key)) is not None:  # another worker was faster
                return completion_of(entry), key, True
            completion = call()
            if parseable(completion.text):
                self.db.set(key, dumps(make_entry(request, completion)))
        return completion, key, False

    def _miss_message(self, key: str, request: LlmRequest) -> str:
        head = " | ".join(ln.strip() for ln in request.messages[-1]["content"].splitlines()[:3])
        instruction = instruction_line(request.messages)
        return (f"llm.cache.mode=replay: no cached answer for key {key} (provider {request.provider}, model "
                f"{request.model}, template {request.template_version}); prompt starts: {head[:160]} … "
                f"{instruction[:160]}. Record it with llm.cache.mode=record (the provider must be reachable) "
                f"or run llm=rules")

    def export(self, provider: str | None = None) -> list[Path]:
        """diskcache → ``llm/<key>.json`` (the form to commit)."""
        self.committed.mkdir(parents=True, exist_ok=True)
        written = []
        for key in self.stored_keys():
            entry = self.get(key)
            if provider and entry["request"]["provider"] != provider:
                continue
            path = self.committed / f"{key}.json"
            fd, tmp = tempfile.mkstemp(dir=self.committed, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(entry, sort_keys=True, indent=1, ensure_ascii=False) + "\n")
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
            written.append(path)
        return written


# ------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    from pipeline.adapt.gate import has_json_object

    parser = argparse.ArgumentParser(prog="python -m pipeline.adapt.cache", description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=REPO_ROOT / "cache", help="llm.cache.dir (default: %(default)s)")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="one line per entry: key, provider, model, created, instruction")
    show = sub.add_parser("show", help="one entry as JSON (a unique key prefix is enough)")
    show.add_argument("key")
    sub.add_parser("verify", help="check every entry: key = hash(request), parseable answer, no credentials")
    export = sub.add_parser("export", help="write diskcache entries to llm/<key>.json for committing")
    export.add_argument("--provider")
    sub.add_parser("import", help="load llm/<key>.json into diskcache, overwriting")
    args = parser.parse_args(argv)
    try:
        with LlmCache(args.dir, "off" if args.command in ("verify", "import") else "record") as cache:
            if args.command == "list":
                for key in cache.stored_keys():
                    e = cache.get(key)
                    instruction = instruction_line(e["request"]["messages"])
                    print(f"{key[:16]}  {e['request']['provider']:9s} {e['request']['model']:22s} "
                          f"{e['meta']['created']}  {instruction[:70]}")
            elif args.command == "show":
                matches = [k for k in cache.stored_keys() if k.startswith(args.key)]
                if len(matches) != 1:
                    print(f"error: {len(matches)} entries match {args.key!r}", file=sys.stderr)
                    return 2
                print(json.dumps(cache.get(matches[0]), indent=1, ensure_ascii=False))
            elif args.command == "verify":
                found = [(str(path), p) for path, p in committed_problems(cache.committed)]
                found += [(f"diskcache {key}", p) for key in cache.stored_keys()
                          for p in problems(cache.get(key), has_json_object)]
                for where, problem in found:
                    print(f"{where}: {problem}")
                print(f"{len(list(cache.committed.glob('*.json')))} committed record(s), {len(cache.stored_keys())} "
                      f"diskcache entries, {len(found)} problem(s)")
                return 1 if found else 0
            elif args.command == "export":
                print(f"wrote {len(cache.export(args.provider))} record(s) to {cache.committed}")
            else:
                print(f"imported {cache.import_committed(overwrite=True)} record(s) from {cache.committed}")
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

