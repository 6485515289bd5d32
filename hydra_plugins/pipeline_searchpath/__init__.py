"""Puts the repository's ``experiments/`` folder on Hydra's search path.

Paper presets live in ``experiments/experiment/<name>.yaml`` and are selected with
``+experiment=<name>``; keeping them outside ``conf/`` separates "what the code takes" from
"which run of the paper this is".
"""

from pathlib import Path

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

EXPERIMENTS_DIR = Path(__file__).resolve().parents[2] / "experiments"


class PipelineExperimentsSearchPath(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        search_path.append(provider="pipeline-experiments", path=f"file://{EXPERIMENTS_DIR}")
