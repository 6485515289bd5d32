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
