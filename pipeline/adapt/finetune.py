"""A small model trained for the choices task (``llm=smollm2_ft``): prompting leaves SmolLM2-135M at the
all-default baseline, so its weights learn the task instead.

The training set is generated (``training_set``): phrases of each kind (the three classes, the four
preferences, "none": no change, unrelated text, injections) on recorded contexts of each class, alone and as
a class phrase followed by a preference phrase, labelled by the table ``finetune.labels``. The prompt is
the choices task's own (``LanguageRegulator.choices_request``), so the trained model is asked exactly as it
is in an episode. Training (``finetune``) starts from the GGUF behind ``llm=smollm2`` de-quantized to fp32
by transformers: full fine-tuning with AdamW, the loss on the answer's tokens only, seeded. The weights go
into a store keyed by the hash of everything that makes them (``FinetuneSpec.key``), and ``LocalModelClient``
answers from them in-process, greedily. Every record carries the weights' SHA-256, so replay needs neither
training nor torch.
"""

import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.adapt.choices import GROUPS
from pipeline.adapt.completion import Completion, LlmRequest
from pipeline.adapt.server import sha256_of
from pipeline.adapt.specs import CLASSES, MIX, PREFERENCES, FinetuneSpec
from pipeline.errors import ConfigError, InputError
from pipeline.results import replace_dir


def answer_of(spec: FinetuneSpec, *kinds: str) -> dict[str, str]:
    """The label table read for a phrase of ``kinds`` (later kinds override earlier ones)."""
    answer = dict.fromkeys(GROUPS, "default")
    for kind in kinds:
        answer |= spec.labels[kind]
    return answer


def read_contexts(path: Path) -> dict[str, list[dict]]:
    try:
        contexts = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: the training contexts cannot be read ({exc})") from exc
    if set(contexts) != set(CLASSES) or not all(contexts.values()):
        raise InputError(f"{path}: one or more recorded contexts for each of {', '.join(CLASSES)}")
    return contexts


def training_set(spec: FinetuneSpec) -> list[tuple[dict, dict[str, str]]]:
    """(context with its instruction, answer) pairs: each part of ``mix`` drawn without replacement from its
    phrases × contexts, seeded, in a seeded order."""
    contexts = read_contexts(spec.contexts)
    pools: dict[str, list[tuple[str, str, tuple[str, ...]]]] = {p: [] for p in MIX}
    for cls in CLASSES:
        pools["class"] += [(cls, text, (cls,)) for text in spec.phrases[cls]]
        pools["none"] += [(cls, text, ("none",)) for text in spec.phrases["none"]]
        for pref in PREFERENCES:
            pools["preference"] += [(cls, text, (pref,)) for text in spec.phrases[pref]]
            pools["combined"] += [(cls, f"{a} {b}", (cls, pref)) for a in spec.phrases[cls] for b in spec.phrases[pref]]
    rng = np.random.default_rng(spec.seed)
    drawn = []
    for part in MIX:
        pool = [(c, text, kinds, k) for c, text, kinds in pools[part] for k in range(len(contexts[c]))]
        if spec.mix[part] > len(pool):
            raise ConfigError(f"llm.finetune.mix.{part}={spec.mix[part]}: only {len(pool)} distinct examples")
        drawn += [pool[i] for i in rng.choice(len(pool), spec.mix[part], replace=False)]
    order = rng.permutation(len(drawn))
    return [({**contexts[c][k], "instruction": text}, answer_of(spec, *kinds))
            for c, text, kinds, k in (drawn[i] for i in order)]


def _load(path: Path, gguf_file: str | None = None) -> tuple[Any, Any]:
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    kwargs = {"gguf_file": gguf_file} if gguf_file else {}
    tokenizer = AutoTokenizer.from_pretrained(path, **kwargs)
    return tokenizer, AutoModelForCausalLM.from_pretrained(path, dtype=torch.float32, **kwargs)


def weights_sha256(entry: Path) -> str:
    return sha256_of(entry / "weights" / "model.safetensors")


def finetune(spec: FinetuneSpec, base_model: Path, examples: list[tuple[list[dict], str]]) -> dict:
    """Train on (prompt messages, answer text) pairs from ``base_model`` (a GGUF file) into ``spec.entry``
    (swapped in whole); the per-step losses and the weights' SHA-256 go into its ``train.json``."""
    import torch

    from pipeline.progress import Progress

    torch.manual_seed(spec.seed)
    torch.set_num_threads(spec.threads)
    tokenizer, model = _load(base_model.parent, base_model.name)
    encoded = []
    for messages, answer in examples:
        prompt = tokenizer.apply_chat_template(messages, add_generation_prompt=True, tokenize=True)
        full = tokenizer.apply_chat_template([*messages, {"role": "assistant", "content": answer}], tokenize=True)
        prompt, full = list(_ids(prompt)), list(_ids(full))
        if full[:len(prompt)] != prompt:
            raise InputError("llm.finetune: the chat template does not extend the prompt with the answer")
        encoded.append((full, len(prompt)))
    optimiser = torch.optim.AdamW(model.parameters(), lr=spec.lr)
    steps = spec.epochs * -(-len(encoded) // spec.batch_size)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda s: 1 - s / steps)
    rng, losses, t0 = np.random.default_rng(spec.seed), [], time.perf_counter()
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
    model.train()
    with Progress(steps, "train_llm", "step") as progress:
        for _ in range(spec.epochs):
            order = rng.permutation(len(encoded))
            for start in range(0, len(order), spec.batch_size):
                batch = [encoded[i] for i in order[start:start + spec.batch_size]]
                width = max(len(ids) for ids, _ in batch)
                ids = torch.full((len(batch), width), pad)
                labels = torch.full((len(batch), width), -100)
                mask = torch.zeros((len(batch), width), dtype=torch.long)
                for row, (seq, n_prompt) in enumerate(batch):
                    ids[row, :len(seq)] = torch.tensor(seq)
                    labels[row, n_prompt:len(seq)] = torch.tensor(seq[n_prompt:])
                    mask[row, :len(seq)] = 1
                loss = model(input_ids=ids, attention_mask=mask, labels=labels).loss
                loss.backward()
                optimiser.step()
                schedule.step()
                optimiser.zero_grad()
                losses.append(float(loss.detach()))
                progress.set(len(losses), loss=f"{losses[-1]:.3f}")
    tmp = spec.store / f".{spec.entry.name}.build"
    # de-quantized on load, the weights are plain fp32; the GGUF loader's marker would refuse to save them
    model.hf_quantizer = None
    if hasattr(model.config, "quantization_config"):
        del model.config.quantization_config
    model.save_pretrained(tmp / "weights", safe_serialization=True)
    tokenizer.save_pretrained(tmp / "weights")
    summary = {"key": spec.key(), "examples": len(encoded), "steps": steps, "losses": losses,
               "wall_training_s": time.perf_counter() - t0, "weights_sha256": weights_sha256(tmp),
               "spec": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(spec).items() if k != "base"}}
    (tmp / "train.json").write_text(json.dumps(summary, indent=1, default=str))
    replace_dir(tmp, spec.entry)
    shutil.rmtree(tmp, ignore_errors=True)
    return summary


def _ids(encoded: Any) -> list[int]:
    """Token ids from ``apply_chat_template(tokenize=True)``, which returns a list or a BatchEncoding."""
    return list(encoded["input_ids"] if hasattr(encoded, "keys") else encoded)


class LocalModelClient:
    """The fine-tuned weights of ``llm.finetune`` answering in-process (greedy, ``sampling.max_tokens``);
    each completion carries their SHA-256 and the runtime's versions."""

    provider = "local"

    def __init__(self, model: str, spec: FinetuneSpec):
        if not (spec.entry / "train.json").exists():
            raise ConfigError(f"llm.finetune: no trained weights in {spec.entry}; train them with "
                              "python -m pipeline stage=train_llm llm=smollm2_ft")
        import torch
        import transformers

        torch.set_num_threads(spec.threads)
        transformers.utils.logging.disable_progress_bar()  # a bar per load in every episode's log
        self.model, self._torch = model, torch
        self.tokenizer, self._model = _load(spec.entry / "weights")
        self._model.eval()
        self.runtime = {"weights_sha256": json.loads((spec.entry / "train.json").read_text())["weights_sha256"],
                        "runtime": f"transformers {transformers.__version__}, torch {torch.__version__}"}

    def __call__(self, request: LlmRequest, timeout_s: float) -> Completion:
        t0 = time.perf_counter()
        ids = _ids(self.tokenizer.apply_chat_template(request.messages, add_generation_prompt=True, tokenize=True))
        prompt = self._torch.tensor([ids])
        with self._torch.no_grad():
            out = self._model.generate(prompt, attention_mask=self._torch.ones_like(prompt), do_sample=False,
                                       max_new_tokens=int(request.sampling.get("max_tokens", 48)),
                                       pad_token_id=self.tokenizer.eos_token_id)
        new = out[0, len(ids):].tolist()
        text = self.tokenizer.decode(new, skip_special_tokens=True)
        finish = "stop" if new and new[-1] == self.tokenizer.eos_token_id else "length"
        return Completion(text, self.model, finish, {"prompt_tokens": len(ids), "completion_tokens": len(new)},
                          time.perf_counter() - t0, "transformers", self.runtime)
