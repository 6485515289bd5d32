"""One module per Hydra stage. Each exposes ``run(cfg, out_dir, run) -> metrics``.

A stage takes the composed config, writes its artifacts under ``out_dir`` and returns its headline
numbers; the runner (``pipeline.app``) writes them to ``metrics.json`` and MLflow.
"""

import importlib
from types import ModuleType

from pipeline.errors import ConfigError

STAGES: dict[str, str] = {
    "bench": "pipeline.stages.bench",
    "imu": "pipeline.stages.imu",
    "control": "pipeline.stages.control",
    "datagen": "pipeline.stages.datagen",
    "train": "pipeline.stages.train",
    "ablation": "pipeline.stages.ablation",
    "compare": "pipeline.stages.compare",
    "train_ppo": "pipeline.stages.train_ppo",
    "generalize": "pipeline.stages.generalize",
    "report": "pipeline.stages.report",
    "verify": "pipeline.stages.verify",
}


def load(name: str) -> ModuleType:
    if name not in STAGES:
        raise ConfigError(f"stage {name!r} is not implemented; available: {', '.join(sorted(STAGES))}")
    return importlib.import_module(STAGES[name])
