"""What passes between the regulator, the cache and an LLM client: a request (messages and the sampling
settings that reach the key), a completion or an ``LlmError``, and the ``Client`` interface every provider
and the managed local server implement. Below all of them, so none imports another for its types."""

from dataclasses import dataclass, field
from typing import Any, Protocol

# Sampling parameters that reach the provider and the cache key; anything else in llm.sampling is an error,
# so no setting can change the answer without changing the key.
SAMPLING_KEYS = ("temperature", "seed", "top_p", "max_tokens", "response_format")
# A scoring request's template version ends so (``llm.decode=score``): its answer is the log-likelihood of
# each candidate answer (``choices.candidates``) after its messages, as JSON, not generated text.
SCORE_SUFFIX = "+score-v1"


@dataclass(frozen=True)
class LlmRequest:
    provider: str
    model: str
    template_version: str
    messages: list[dict[str, str]]
    sampling: dict[str, Any] = field(default_factory=dict)

    @property
    def scoring(self) -> bool:
        return self.template_version.endswith(SCORE_SUFFIX)


@dataclass(frozen=True)
class Completion:
    text: str
    returned_model: str
    finish_reason: str
    usage: dict[str, int]
    latency_s: float
    sdk: str
    runtime: dict[str, str] = field(default_factory=dict)  # a local server's model file SHA-256 and version


class LlmError(RuntimeError):
    """``retry_after``: the seconds a 429 or 503 asked for (its Retry-After header), if any."""

    def __init__(self, message: str, retryable: bool = False, retry_after: float | None = None):
        super().__init__(message)
        self.retryable, self.retry_after = retryable, retry_after


class Client(Protocol):
    provider: str
    model: str

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion: ...
