"""Errors that carry a one-line, user-facing message (what is wrong, and where)."""

import re


class PipelineError(Exception):
    """Bad input to the pipeline: a config value, a file, a log. The message names the culprit."""


class ConfigError(PipelineError):
    """A config value that cannot be used; the message names its key."""


class InputError(PipelineError):
    """An input file or data set that cannot be used; the message names the file and the field."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread: a run ends KILLED, as on Ctrl-C (never FAILED, never RUNNING)."""


# Something shaped like an API key or a bearer token: refused in config and overrides, redacted in messages.
SECRET = re.compile(r"\b(sk-[A-Za-z0-9_-]{12,}|Bearer\s+\S{12,})")


def redact(text: str) -> str:
    return SECRET.sub("***", text)
