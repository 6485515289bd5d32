"""The replayable LLM cache: every prompt/response hashed into diskcache, so runs replay offline.

Key = SHA-256 of canonical JSON (sorted keys, fixed separators, no NaN; integral numbers as ints,
numpy scalars as Python numbers) of {key schema, provider, model, prompt template version,
messages, the allow-listed sampling parameters}. Entries hold the request, the response text, the
SHA-256 of the response (so an edited answer is caught as surely as an edited prompt) and metadata
(returned model, created, SDK, latency, token usage; a local server's model file SHA-256 and
runtime version) — never keys, headers or base URLs — and only
successful, parseable answers are stored.

Modes (``llm.cache.mode``): ``replay`` never calls the client, a miss is an error naming the key;
``record`` serves hits and stores misses; ``refresh`` calls and overwrites; ``off`` calls and
stores nothing. A per-key file lock makes concurrent workers of a multirun send one request per
key; diskcache (SQLite) keeps entries whole across processes.

Two forms on disk: ``llm.cache.dir/.diskcache/`` (git-ignored, fast lookups) and
``llm.cache.records/<key>.json`` (committed, one reviewable JSON record per entry). Every committed
record is checked when a cache opens and imported where diskcache lacks it or holds something else;
a record with a problem (its key not the hash of its request, its digest not that of its response,
an unknown schema, not JSON) is an error naming the file. Diskcache entries are checked against
their key and digest on every read. ``python -m pipeline.adapt.cache list|show|verify|export|import|
prune`` moves between the forms; ``prune --keep LEDGER`` keeps only the records a ledger
(``reports/runs.csv``) names.
"""

import argparse
import datetime as dt
import hashlib
import json
import os
import sqlite3
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline import WORK_ROOT
from pipeline.adapt.completion import SAMPLING_KEYS, Completion, LlmRequest
from pipeline.errors import SECRET, ConfigError, InputError, PipelineError, environment_secrets
from pipeline.results import canonical, canonical_json

KEY_SCHEMA = 2  # 2: records carry response_sha256
MODES = ("replay", "record", "refresh", "off")
# what must never be stored: credentials, headers, endpoints
_FORBIDDEN_FIELDS = {"api_key", "authorization", "headers", "base_url", "base_http_api_url"}


# Committed records already checked in this process, by (path, size, mtime): a cache opened again (verify
# opens one per row) re-reads only what changed, so opening costs a lookup per record, not a hash.
_CHECKED: dict[tuple[str, int, int], str] = {}


class CacheMiss(PipelineError):
    """Replay mode and no entry for the request."""


def instruction_line(messages: list[dict[str, str]]) -> str:
    """The prompt's instruction line (for listings and miss messages), or ''."""
    return next((ln.strip() for ln in messages[-1]["content"].splitlines() if '"instruction"' in ln), "")


def request_document(request: LlmRequest) -> dict[str, Any]:
    return {"schema": KEY_SCHEMA, "provider": request.provider, "model": request.model,
            "template_version": request.template_version, "messages": request.messages,
            "sampling": {k: request.sampling[k] for k in SAMPLING_KEYS if k in request.sampling}}


def request_key(request: LlmRequest) -> str:
    return hashlib.sha256(canonical_json(request_document(request), where="request").encode()).hexdigest()


def _request_of(entry: dict) -> LlmRequest:
    r = entry["request"]
    return LlmRequest(r["provider"], r["model"], r["template_version"], r["messages"], r["sampling"])


def response_digest(response: dict[str, Any]) -> str:
    return hashlib.sha256(canonical_json(response).encode()).hexdigest()


def make_entry(request: LlmRequest, completion: Completion) -> dict[str, Any]:
    doc = request_document(request)
    response = canonical({"text": completion.text, "returned_model": completion.returned_model,
                          "finish_reason": completion.finish_reason, "usage": completion.usage}, "response")
    return canonical({"key": request_key(request), "request": doc, "response": response,
                      "response_sha256": response_digest(response),
                      "meta": {"created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                               "sdk": completion.sdk, "latency_s": round(completion.latency_s, 4),
                               **({"runtime": completion.runtime} if completion.runtime else {})}})


def integrity_problem(entry: Any) -> str | None:
    """Why an entry is not what its key and digest say (None: it is): a changed prompt or answer, or
    a record of another schema."""
    try:
        schema = entry["request"]["schema"]
        if schema != KEY_SCHEMA:
            return f"schema version {schema!r} is not {KEY_SCHEMA} (re-record it)"
        if request_key(_request_of(entry)) != entry["key"]:
            return "its key is not the hash of its request (the prompt or a setting was edited)"
        if response_digest(entry["response"]) != entry["response_sha256"]:
            return "response_sha256 is not the hash of its response (the answer was edited)"
    except (KeyError, TypeError, ValueError) as exc:
        return f"malformed entry ({type(exc).__name__}: {exc})"[:200]
    return None


def completion_of(entry: dict) -> Completion:
    r = entry["response"]
    return Completion(r["text"], r["returned_model"], r["finish_reason"], r["usage"],
                      float(entry["meta"]["latency_s"]), entry["meta"]["sdk"], entry["meta"].get("runtime", {}))


def problems(entry: Any, parseable: Callable[[str], bool], environment: bool = False) -> list[str]:
    """Why an entry must not be served or committed (empty: fine). With ``environment`` (before an entry is
    stored or exported, and in ``cache verify``), the environment's credential values are looked for too,
    whatever their shape."""
    if (problem := integrity_problem(entry)) is not None:
        return [problem]
    found, secrets = [], list(environment_secrets().items()) if environment else []
    if not parseable(entry["response"]["text"]):
        found.append("the response holds no JSON object")

    def walk(node: Any, where: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if str(k).lower() in _FORBIDDEN_FIELDS:
                    found.append(f"forbidden field {where}.{k}")
                walk(v, f"{where}.{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{where}[{i}]")
        elif isinstance(node, str) and SECRET.search(node):
            found.append(f"something like a credential in {where}")
        elif isinstance(node, str) and (name := next((k for k, v in secrets if v in node), None)):
            found.append(f"the value of ${name} in {where}")
    walk(entry, "entry")
    return found


def read_record(path: Path, environment: bool = False) -> tuple[dict | None, list[str]]:
    """(the committed record, its problems; ``environment``: as ``problems``)."""
    from pipeline.adapt.gate import has_json_object

    try:
        entry = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        return None, [f"not a JSON cache record ({type(exc).__name__}: {exc})"[:200]]
    bad = problems(entry, has_json_object, environment)
    if not bad and entry["key"] != path.stem:
        bad = ["the file name is not the entry's key"]
    return entry, bad


def committed_problems(directory: Path) -> list[tuple[Path, str]]:
    """Every problem of the committed records, file by file, the environment's credentials looked for too."""
    return [(path, p) for path in record_paths(directory) for p in read_record(path, environment=True)[1]]


def record_paths(directory: Path) -> list[Path]:
    return sorted(directory.glob("*.json")) if directory.is_dir() else []


def store_error(exc: BaseException, store: Path, committed: Path) -> InputError:
    """One line for a cache store that fails, with the remedy that fits: a read-only folder and a full disk
    are not a corrupt database, and deleting the folder would help neither."""
    text, existing = str(exc).lower(), store
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if isinstance(exc, PermissionError) or "readonly" in text or not os.access(existing, os.W_OK):
        return InputError(f"{store}: the LLM cache store is read-only ({exc}); make it writable, or point "
                          "llm.cache.dir at a folder you can write")
    if getattr(exc, "errno", None) == 28 or "disk is full" in text or "no space" in text:
        return InputError(f"{store}: the disk holding the LLM cache store is full ({exc}); free space there, or "
                          "point llm.cache.dir elsewhere")
    if isinstance(exc, sqlite3.DatabaseError):
        return InputError(f"{store}: not a readable cache database ({exc}); delete the folder to rebuild it from "
                          f"{committed}")
    return InputError(f"{store}: the LLM cache store cannot be used ({exc})")


class LlmCache:
    """``directory``: where ``.diskcache/`` lives; ``records``: the committed records (default
    ``directory/llm``)."""

    def __init__(self, directory: Path, mode: str, records: Path | None = None):
        if mode not in MODES:
            raise ConfigError(f"llm.cache.mode={mode!r}: one of {', '.join(MODES)}")
        import diskcache

        self.mode, self.dir = mode, Path(directory)
        self.committed = Path(records) if records is not None else self.dir / "llm"
        self._locks = self.dir / ".diskcache" / "locks"
        store = self.dir / ".diskcache" / "entries"
        try:
            self._locks.mkdir(parents=True, exist_ok=True)
            self.db = diskcache.Cache(str(store))
            self.db.get("")  # a corrupt SQLite file fails here, not at the first lookup
            if mode != "off":
                self.import_committed()
        except (OSError, sqlite3.DatabaseError) as exc:
            raise store_error(exc, store, self.committed) from None

    def _set(self, key: str, text: str) -> None:
        try:
            self.db.set(key, text)
        except (OSError, sqlite3.DatabaseError) as exc:
            raise store_error(exc, self.dir / ".diskcache" / "entries", self.committed) from None

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "LlmCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def import_committed(self, overwrite: bool = False) -> int:
        """Check every committed record (once per process while its size and mtime hold); load those
        diskcache lacks or holds otherwise (all with ``overwrite``). The first record with a problem is an
        error naming its file."""
        loaded = 0
        for path in record_paths(self.committed):
            stat = path.stat()
            seen = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
            if (text := _CHECKED.get(seen)) is None:
                entry, bad = read_record(path)
                if bad:
                    raise InputError(f"{path}: {bad[0]} (python -m pipeline.adapt.cache verify lists every problem)")
                text = _CHECKED[seen] = canonical_json(entry)
            if overwrite or self.db.get(path.stem) != text:
                self._set(path.stem, text)
                loaded += 1
        return loaded

    def get(self, key: str) -> dict | None:
        """The entry under ``key``, checked against its key and digest; None when there is none."""
        raw = self.db.get(key)
        if raw is None:
            return None
        where = f"{self.dir / '.diskcache'}: entry {key}"
        try:
            entry = json.loads(raw)
        except (TypeError, json.JSONDecodeError, RecursionError) as exc:
            raise InputError(f"{where} is corrupt ({exc}); delete the folder to rebuild it from "
                             f"{self.committed}") from exc
        problem = integrity_problem(entry) or (None if entry["key"] == key else "it is stored under another key")
        if problem:
            raise InputError(f"{where}: {problem}; delete the folder to rebuild it from {self.committed}")
        return entry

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

        # one lock per key prefix (256 files at most): the same key always takes the same lock
        with FileLock(self._locks / f"{key[:2]}.lock"):
            if self.mode == "record" and (entry := self.get(key)) is not None:  # another worker was faster
                return completion_of(entry), key, True
            completion = call()
            entry = make_entry(request, completion)
            if not problems(entry, parseable, environment=True):  # parseable, no credential: the only kind stored
                self._set(key, canonical_json(entry))
        return completion, key, False

    def _miss_message(self, key: str, request: LlmRequest) -> str:
        head = " | ".join(ln.strip() for ln in request.messages[-1]["content"].splitlines()[:3])
        instruction = instruction_line(request.messages)
        return (f"llm.cache.mode=replay: no cached answer for key {key} (provider {request.provider}, model "
                f"{request.model}, template {request.template_version}); prompt starts: {head[:160]} … "
                f"{instruction[:160]}. Record it with llm.cache.mode=record (the provider must be reachable) "
                f"or run llm=rules")

    def export(self, provider: str | None = None, keys: list[str] | None = None,
               into: Path | None = None) -> list[Path]:
        """diskcache → ``<records>/<key>.json`` (the form to commit): every entry, those of ``provider``,
        or exactly ``keys`` (a key diskcache lacks is an error), into ``into`` (default: the records). Each
        entry is checked first (``problems``: the secret scan included); one with a problem is an error."""
        from pipeline.adapt.gate import has_json_object

        into = Path(into) if into is not None else self.committed
        into.mkdir(parents=True, exist_ok=True)
        written = []
        for key in self.stored_keys() if keys is None else list(dict.fromkeys(keys)):
            entry = self.get(key)
            if entry is None:
                raise InputError(f"cache export: no entry {key} in {self.dir / '.diskcache'} (was the episode "
                                 "that used it run with this llm.cache.dir?)")
            if provider and entry["request"]["provider"] != provider:
                continue
            if bad := problems(entry, has_json_object, environment=True):  # the secret scan again, before committing
                raise InputError(f"cache export: entry {key} is not exported: {bad[0]}")
            path = into / f"{key}.json"
            fd, tmp = tempfile.mkstemp(dir=into, suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(entry, sort_keys=True, indent=1, ensure_ascii=False) + "\n")
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
            written.append(path)
        return written


def prune(records: Path, keep: set[str], force: bool = False) -> list[Path]:
    """Delete the committed records whose key is not in ``keep``; return what was deleted. Unless ``force``,
    only a ``keep`` that describes these records may prune them: one naming no key, or keys the folder
    lacks (another ledger, another store), would delete what it cannot account for, and is refused."""
    present = {p.stem for p in record_paths(records)}
    if not force and present and (not keep or not keep <= present):
        absent = sorted(keep - present)
        named = f"name {len(absent)} key(s) that {records} lacks (first {absent[0][:16]})" if keep else "name no key"
        raise InputError(f"cache prune: the ledger(s) {named}, so they do not describe these {len(present)} "
                         "record(s); nothing pruned (--force to prune anyway)")
    gone = [p for p in record_paths(records) if p.stem not in keep]
    for path in gone:
        path.unlink()
    return gone


# ------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    from pipeline.adapt.gate import has_json_object

    parser = argparse.ArgumentParser(prog="python -m pipeline.adapt.cache", description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=WORK_ROOT / "cache", help="llm.cache.dir (default: %(default)s)")
    parser.add_argument("--records", type=Path, help="llm.cache.records, the committed records (default: DIR/llm)")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="one line per entry: key, provider, model, created, instruction")
    show = sub.add_parser("show", help="one entry as JSON (a unique key prefix is enough)")
    show.add_argument("key")
    sub.add_parser("verify", help="check every entry: key = hash(request), parseable answer, no credentials")
    export = sub.add_parser("export", help="write diskcache entries to llm/<key>.json for committing")
    export.add_argument("--provider")
    sub.add_parser("import", help="load the records (llm/<key>.json) into diskcache, overwriting")
    prune_cmd = sub.add_parser("prune", help="delete the committed records that no ledger names")
    prune_cmd.add_argument("--keep", type=Path, action="append", required=True, metavar="LEDGER",
                           help="a ledger (reports/runs.csv) whose llm_keys stay; repeatable")
    prune_cmd.add_argument("--force", action="store_true",
                           help="prune even when the ledgers name no key, or keys these records lack")
    args = parser.parse_args(argv)
    try:
        if args.command == "prune":
            from pipeline.results import ledger_keys

            records = args.records or args.dir / "llm"
            gone = prune(records, set(ledger_keys(args.keep)), args.force)
            print(f"pruned {len(gone)} record(s) from {records}; {len(record_paths(records))} kept")
            return 0
        with LlmCache(args.dir, "off" if args.command in ("verify", "import") else "record", args.records) as cache:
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
                          for p in problems(cache.get(key), has_json_object, environment=True)]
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

