"""Offline reproduction pipeline for language-guided terrain-adaptive neural MPC.

Importing the package registers the OmegaConf resolvers the configs in ``conf/`` use.
"""

from pathlib import Path

from omegaconf import OmegaConf

REPO_ROOT = Path(__file__).resolve().parents[1]

OmegaConf.register_new_resolver("repo_root", lambda: str(REPO_ROOT), replace=True)
