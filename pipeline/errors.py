"""Errors that carry a one-line, user-facing message (what is wrong, and where)."""

import os
import re


class PipelineError(Exception):
    """Bad input to the pipeline: a config value, a file, a log. The message names the culprit."""


class ConfigError(PipelineError):
    """A config value that cannot be used; the message names its key."""


class InputError(PipelineError):
    """An input file or data set that cannot be used; the message names the file and the field."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread: a run ends KILLED, as on Ctrl-C (never FAILED, never RUNNING)."""


# Something shaped like an API key, a bearer token or a URL's user:password@: refused in config and
# overrides, redacted in messages.
SECRET = re.compile(r"\b(sk-[A-Za-z0-9_-]{12,}|Bearer\s+\S{12,})|(?<=://)[^/\s:@]+:[^/\s@]+@")
# Environment variables whose values are credentials, by name (the LLM keys, tokens, passwords).
SECRET_VARIABLE = re.compile(r"(^|_)KEY$|TOKEN|SECRET|PASSWORD|PASSWD", re.I)


def environment_secrets() -> dict[str, str]:
    """{variable: value} of the environment's credentials (values of 8 characters or more): what a
    scan must find verbatim, whatever its shape."""
    return {k: v for k, v in os.environ.items() if SECRET_VARIABLE.search(k) and len(v) >= 8}


def redact(text: str) -> str:
    for value in environment_secrets().values():
        text = text.replace(value, "***")
    return SECRET.sub("***", text)


def first_line(exc: BaseException, limit: int = 160) -> str:
    """The first non-empty line of an exception's message (its class name when it has none), at most
    ``limit`` characters: a library's multi-line error inside one of ours."""
    line = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
    return line[:limit]


def one_line(exc: BaseException) -> str:
    """The message and the first line of each explicit cause, joined on one line.

    OmegaConf errors append ``full_key:``/``object_type=`` detail lines; only their first line is kept.
    """
    parts: list[str] = []
    while exc is not None:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        if type(exc).__module__.split(".")[0] == "omegaconf":
            lines = lines[:1]
        text = " ".join(lines).split(" Config search path:")[0] or type(exc).__name__
        if text not in parts:
            parts.append(text)
        exc = exc.__cause__
    return " — ".join(parts)
