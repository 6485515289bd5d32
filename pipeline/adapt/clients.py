"""The LLM behind eq. 15b: DashScope (the paper's Qwen-Plus), any OpenAI-compatible server, or the
offline rule-based regulator. Every client maps an ``LlmRequest`` to a ``Completion`` or raises
``LlmError``; ``complete`` adds the timeouts, bounded retries with backoff on 429/5xx/timeouts and
the overall deadline. API keys come from the environment only and never leave this module.
"""

import contextlib
import hashlib
import json
import logging
import os
import threading
import time
import warnings
from collections.abc import Iterator
from typing import Any

from pipeline.adapt.choices import ChoiceSet, candidates
from pipeline.adapt.completion import Client, Completion, LlmError, LlmRequest
from pipeline.adapt.prompt import CHOICES_VERSION, chatml, context_of
from pipeline.adapt.specs import LlmSpec
from pipeline.errors import ConfigError, environment_secrets
from pipeline.results import canonical_json

# Past this an answer is not one (the task's answer is a few hundred characters): unusable, never parsed.
MAX_ANSWER_CHARS = 65_536


def token_counts(usage: object) -> dict[str, int]:
    """The usage block's token counts that are counts (non-negative integers); NaN, text and the rest dropped."""
    items = usage.items() if isinstance(usage, dict) else ()
    return {str(k): v for k, v in items if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**53}


def retry_after(headers: object) -> float | None:
    """Retry-After in seconds (the delta form; an HTTP date is not waited for)."""
    try:
        value = float(headers.get("retry-after")) if headers is not None and headers.get("retry-after") else None
    except (TypeError, ValueError):
        return None
    return value if value is not None and 0 <= value < 3600 else None


def api_key(llm: LlmSpec) -> str | None:
    """The key from the environment variable ``llm.api_key_env`` (null: a local server without keys)."""
    if not llm.api_key_env:
        return None
    key = os.environ.get(llm.api_key_env, "")
    if not key:
        raise ConfigError(f"llm={llm.provider}: set the API key in the environment variable {llm.api_key_env} "
                          "(keys are never read from configs)")
    return key


def _retryable_status(status: int) -> bool:
    return status == 429 or status >= 500


class DashScopeClient:
    """``dashscope.Generation.call`` in message format; non-200 answers come back as objects, not raised."""

    provider = "dashscope"

    def __init__(self, llm: LlmSpec):
        import dashscope

        self.model, self._key = llm.model, api_key(llm)
        if llm.base_url:
            dashscope.base_http_api_url = llm.base_url
        self._sdk = f"dashscope {dashscope.__version__}"

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion:
        import dashscope
        import requests

        t0 = time.perf_counter()
        try:
            rsp = dashscope.Generation.call(model=request.model, messages=request.messages, api_key=self._key,
                                            result_format="message", request_timeout=timeout_s, **request.sampling)
        except requests.exceptions.Timeout as exc:
            raise LlmError(f"DashScope: no answer within {timeout_s:.1f} s", retryable=True) from exc
        except (ValueError, KeyError, TypeError) as exc:  # an unreadable body (requests' JSONDecodeError too)
            raise LlmError(f"DashScope: unreadable answer ({type(exc).__name__}: {exc})"[:200]) from exc
        except (requests.exceptions.ConnectionError, OSError) as exc:
            raise LlmError(f"DashScope: connection failed ({type(exc).__name__})", retryable=True) from exc
        if rsp.status_code != 200:
            raise LlmError(f"DashScope HTTP {rsp.status_code} {rsp.code}: {rsp.message}"[:300],
                           retryable=_retryable_status(int(rsp.status_code)))
        try:
            choice = rsp.output.choices[0]
            text = choice["message"]["content"]
        except (AttributeError, IndexError, KeyError, TypeError) as exc:
            raise LlmError("DashScope: HTTP 200 without output.choices[0].message.content") from exc
        if not isinstance(text, str):
            raise LlmError(f"DashScope: the answer's content is {type(text).__name__}, not text")
        return Completion(text, str(getattr(rsp.output, "model", None) or request.model),
                          str(choice.get("finish_reason", "")), token_counts(dict(rsp.usage or {})),
                          time.perf_counter() - t0, self._sdk)


class OpenAICompatibleClient:
    """Chat completions on any OpenAI-compatible endpoint (vLLM, Ollama, DashScope compatible mode)."""

    provider = "openai"

    def __init__(self, llm: LlmSpec):
        import openai

        for name in ("httpx", "httpx2"):  # the SDK's HTTP layer logs every request at INFO: 12 a scored answer
            logging.getLogger(name).setLevel(logging.WARNING)
        if not llm.base_url:
            raise ConfigError("llm.base_url: an OpenAI-compatible server needs its URL (e.g. http://localhost:8000/v1)")
        self.model = llm.model
        self._client = openai.OpenAI(api_key=api_key(llm) or "not-needed", base_url=llm.base_url,
                                     max_retries=0)
        self._sdk = f"openai {openai.__version__}"

    @contextlib.contextmanager
    def _errors(self, timeout_s: float) -> Iterator[None]:
        """The SDK's failures as ``LlmError``s: timeouts, lost connections, 429 and 5xx retryable."""
        import openai

        try:
            yield
        except openai.APITimeoutError as exc:
            raise LlmError(f"OpenAI-compatible server: no answer within {timeout_s:.1f} s", retryable=True) from exc
        except openai.APIConnectionError as exc:
            raise LlmError("OpenAI-compatible server: connection failed", retryable=True) from exc
        except openai.APIStatusError as exc:
            raise LlmError(f"OpenAI-compatible server HTTP {exc.status_code}: {exc.message}"[:300],
                           retryable=_retryable_status(exc.status_code),
                           retry_after=retry_after(exc.response.headers)) from exc
        except (openai.APIResponseValidationError, ValueError) as exc:
            raise LlmError(f"OpenAI-compatible server: unreadable answer ({type(exc).__name__}: {exc})"[:200]) from exc

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion:
        if request.scoring:
            return self._score(request, timeout_s)
        t0 = time.perf_counter()
        with self._errors(timeout_s):
            rsp = self._client.chat.completions.create(model=request.model, messages=request.messages,
                                                       timeout=timeout_s, **request.sampling)
        if not rsp.choices or rsp.choices[0].message.content is None:
            raise LlmError("OpenAI-compatible server: an answer without choices[0].message.content")
        content = rsp.choices[0].message.content
        if not isinstance(content, str):  # a server that sends a JSON object, not a string
            raise LlmError(f"OpenAI-compatible server: the answer's content is {type(content).__name__}, not text")
        counts = {"prompt_tokens", "completion_tokens", "total_tokens"}
        usage = token_counts(rsp.usage.model_dump(include=counts)) if rsp.usage else {}
        return Completion(content, str(rsp.model or request.model), str(rsp.choices[0].finish_reason or ""), usage,
                          time.perf_counter() - t0, self._sdk)

    def _score(self, request: LlmRequest, timeout_s: float) -> Completion:
        """``llm.decode=score`` on llama.cpp's server: for each candidate (``choices.candidates``) one
        completions request on the chat prompt (``prompt.chatml``) plus the candidate's prefix, its option
        forced by a logit bias (``logit_bias_type: tokens``, llama.cpp's) and one token decoded. The server
        reports that token's log-probability from the logits before the bias, so it is the model's own
        log p(option | prompt, prefix). The answer: {group: {option: log p}} as JSON. The prompt is the same
        in every request, so the server evaluates it once and each candidate costs a few tokens."""
        t0, deadline = time.perf_counter(), time.monotonic() + timeout_s
        prompt, scores, usage, todo = chatml(request.messages), {}, {}, candidates()
        for group, option, prefix in todo:
            left = deadline - time.monotonic()
            if left <= 0:
                raise LlmError(f"OpenAI-compatible server: {len(todo)} candidates not scored within "
                               f"{timeout_s:.1f} s", retryable=True)
            with self._errors(left), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # the SDK marks legacy completions so
                rsp = self._client.completions.create(
                    model=request.model, prompt=prompt + prefix, max_tokens=1, temperature=0, logprobs=1,
                    timeout=left, extra_body={"logit_bias": {option: 100.0}, "logit_bias_type": "tokens"})
            logprobs = rsp.choices[0].logprobs if rsp.choices else None
            if not logprobs or not logprobs.tokens or logprobs.token_logprobs[0] is None:
                raise LlmError("OpenAI-compatible server: a scoring answer without logprobs (not llama.cpp's server?)")
            if logprobs.tokens[0] != option:
                raise LlmError(f"OpenAI-compatible server: {option!r} after {prefix!r} is not one token "
                               f"(decoded {logprobs.tokens[0]!r}); the model cannot be scored this way")
            scores.setdefault(group, {})[option] = round(float(logprobs.token_logprobs[0]), 6)
            usage = usage or token_counts(rsp.usage.model_dump(include={"prompt_tokens"}) if rsp.usage else {})
        usage["completion_tokens"] = len(todo)  # one forced token per candidate
        return Completion(json.dumps(scores), str(rsp.model or request.model), "scored", usage,
                          time.perf_counter() - t0, self._sdk)


class RulesClient:
    """Not an LLM: a transparent regulator over the prompt's context (terrain class, instruction).

    Every rule of ``llm.rules`` whose terrain classes contain the context's class and whose keywords
    (any; none = always) occur in the instruction contributes its edits, later rules overriding
    earlier ones. The answer is prose naming the matched rules plus a fenced JSON object, so it
    takes the same extraction path as an LLM's: the edits, or for the choices task (``choices``) the
    choices nearest to them (``ChoiceSet.of_edits``). The model name carries a hash of the rule table, and
    for the choices task of the choice mapping: editing either never replays an old answer.
    """

    provider = "rules"

    def __init__(self, llm: LlmSpec, choices: ChoiceSet | None = None):
        self.rules, self.choices = list(llm.rules), choices  # each rule's keys checked by LlmSpec.from_config
        table = canonical_json(self.rules, normalise=False)  # the spelling the committed rule-table ids were made with
        self.model = f"{llm.model}-{hashlib.sha256(table.encode()).hexdigest()[:10]}"
        if llm.task == "choices":
            if choices is None:
                raise ConfigError("llm.task=choices: the rule table answers through adapt.choices")
            self.model += f"-{choices.digest()}"

    def edits_for(self, terrain: str, instruction: str) -> tuple[list[str], dict[str, float]]:
        """(the names of the rules that match, their edits merged in order) for a class and an instruction."""
        matched, edits, instruction = [], {}, instruction.lower()
        for rule in self.rules:
            words = rule.get("keywords") or []
            if terrain in rule["terrain"] and (not words or any(w.lower() in instruction for w in words)):
                matched.append(rule["name"])
                edits.update(rule["edits"])
        return matched, edits

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion:
        t0 = time.perf_counter()
        context = context_of(request.messages)
        terrain = context["terrain"]["class"]
        matched, edits = self.edits_for(terrain, context["instruction"])
        answer = self.choices.of_edits(edits) if request.template_version == CHOICES_VERSION else edits
        text = (f"Rule-based regulator (not an LLM); terrain class {terrain!r}; matched rules: "
                f"{', '.join(matched) or 'none'}.\n```json\n{json.dumps(answer, sort_keys=True)}\n```")
        return Completion(text, self.model, "stop", {}, time.perf_counter() - t0, "rules")


CLIENTS: dict[str, type] = {"dashscope": DashScopeClient, "openai": OpenAICompatibleClient, "rules": RulesClient}


def model_id(llm: LlmSpec, choices: ChoiceSet | None = None) -> str:
    """The model name that goes into the cache key: with the rule table's hash for ``rules`` (and the choice
    mapping's for its choices task), with the fine-tuning's for a ``local`` model."""
    if llm.provider == "rules":
        return RulesClient(llm, choices).model
    return f"{llm.model}-{llm.finetune.key()[:12]}" if llm.provider == "local" else llm.model


def _attempt(client: Client, request: LlmRequest, timeout_s: float) -> Completion:
    """One call that returns within ``timeout_s``, however the server sends its bytes: an SDK's timeout
    bounds each read, not the whole answer, so a server trickling a byte a second would hold it for ever.
    The call runs in a daemon thread; one past its time is abandoned (retryable)."""
    box: dict[str, Any] = {}

    def call() -> None:
        try:
            box["completion"] = client(request, timeout_s)
        except BaseException as exc:  # handed to the caller's thread
            box["error"] = exc

    worker = threading.Thread(target=call, name="llm-attempt", daemon=True)
    worker.start()
    worker.join(timeout_s + 0.5)  # the SDK's own timeout first, where it fires
    if worker.is_alive():
        raise LlmError(f"{client.provider}: no whole answer within {timeout_s:.1f} s", retryable=True)
    if "error" in box:
        raise box["error"]
    return box["completion"]


def usable(completion: Completion, provider: str) -> Completion:
    """The completion, or an ``LlmError`` for one that must go nowhere: an answer past ``MAX_ANSWER_CHARS``,
    or one that holds a credential of the environment (a server that echoes the Authorization header)."""
    if len(completion.text) > MAX_ANSWER_CHARS:
        raise LlmError(f"{provider}: an answer of {len(completion.text)} characters (at most {MAX_ANSWER_CHARS})")
    seen = json.dumps([completion.text, completion.returned_model, completion.finish_reason, completion.runtime])
    leaked = [name for name, value in environment_secrets().items() if value in seen]
    if leaked:
        raise LlmError(f"{provider}: the answer holds the value of ${leaked[0]} (a server echoing the request's "
                       "headers?); it is not used, stored or logged")
    return completion


def complete(client: Client, request: LlmRequest, llm: LlmSpec) -> Completion:
    """One answer within ``llm.deadline_s``: per-attempt timeout (the whole answer, not each read), retries
    with exponential backoff, or the server's Retry-After where it sends one; a usable answer or ``LlmError``."""
    deadline = time.monotonic() + llm.deadline_s
    attempts, attempt = llm.max_retries + 1, 0
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise LlmError(f"{client.provider}: overall deadline of {llm.deadline_s} s passed")
        try:
            if hasattr(client, "ready"):  # a managed local server: started again here if it died
                client.ready()
            return usable(_attempt(client, request, min(llm.timeout_s, left)), client.provider)
        except LlmError as exc:
            wait = llm.backoff_s * 2**attempt if exc.retry_after is None else exc.retry_after
            attempt += 1
            if not exc.retryable or attempt == attempts or time.monotonic() + wait >= deadline:
                raise LlmError(f"{exc} (attempt {attempt}/{attempts})", exc.retryable) from exc
            time.sleep(wait)
