"""Errors that carry a one-line, user-facing message (what is wrong, and where)."""


class PipelineError(Exception):
    """Bad input to the pipeline: a config value, a file, a log. The message names the culprit."""


class ConfigError(PipelineError):
    """A config value that cannot be used; the message names its key."""


class InputError(PipelineError):
    """An input file or data set that cannot be used; the message names the file and the field."""
