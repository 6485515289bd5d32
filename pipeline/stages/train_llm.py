"""Stage ``train_llm``: the small model trained for the choices task (``llm=smollm2_ft``, ``finetune.py``).

``python -m pipeline stage=train_llm llm=smollm2_ft`` → ``.models/llm/<hash>/`` (weights, tokenizer,
``train.json`` with the per-step losses and the weights' SHA-256), found again by the ``local`` client. The
examples are asked exactly as the regulator asks (``LanguageRegulator.choices_request``). Weights already in
the store are not trained again. Needs ``make local-llm`` (the base GGUF) and ``make local-llm-train``.
"""

import json
from pathlib import Path

from omegaconf import DictConfig

from pipeline.adapt.finetune import finetune, training_set
from pipeline.adapt.regulator import LanguageRegulator
from pipeline.adapt.server import pinned_model
from pipeline.adapt.specs import AdaptationSpec, LlmSpec
from pipeline.errors import ConfigError
from pipeline.results import Scalar
from pipeline.tracking.mlflow import MlflowRun


def run(cfg: DictConfig, out_dir: Path, run: MlflowRun) -> dict[str, Scalar]:
    llm = LlmSpec.from_config(cfg.llm)
    if llm.finetune is None or llm.task != "choices":
        raise ConfigError(f"stage=train_llm trains a choices model from llm.finetune (llm=smollm2_ft), "
                          f"not llm.provider={llm.provider!r} with task {llm.task!r}")
    spec = llm.finetune
    if not (spec.entry / "train.json").exists():
        _, base, _ = pinned_model(spec.base, "llm.finetune.base.sha256")
        adapt = AdaptationSpec.from_config(cfg)
        asker = LanguageRegulator(llm, adapt.editable, adapt.choices, float(cfg.sim.control_dt),
                                  float(cfg.controller.terminal_scale), out_dir)
        examples = [(asker.choices_request(context).messages, json.dumps(answer))
                    for context, answer in training_set(spec)]
        asker.close()
        finetune(spec, base, examples)
    summary = json.loads((spec.entry / "train.json").read_text())
    run.log_artifact(spec.entry / "train.json")
    for step, loss in enumerate(summary["losses"]):
        run.log_metrics({"train.loss": loss}, step=step)
    return {"store_entry": str(spec.entry), "examples": summary["examples"], "steps": summary["steps"],
            "loss_first": summary["losses"][0], "loss_last": summary["losses"][-1],
            "weights_sha256": summary["weights_sha256"], "wall_training_s": summary["wall_training_s"]}
