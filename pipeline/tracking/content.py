"""One content hash for every store and provenance key: what determines a result, not where it is.

``content_hash(cfg, include=…, exclude=…)`` hashes the ``include``d config nodes (dotted keys, resolved)
as canonical JSON, without where things are stored (``STORAGE_KEYS``), how many workers or threads
compute them (``EXECUTION_KEYS``: the result is the same), how runs are named and summarised
(``TRACKING_KEYS``) and any ``exclude``d dotted key; a path that
still appears (a log file, say) is written relative to the checkout. So moving the checkout, or
changing ``data.workers``, keeps every dataset, model, policy and config hash.
"""

import hashlib
from collections.abc import Iterable
from typing import Any

from omegaconf import DictConfig, OmegaConf

from pipeline.results import canonical_json

STORAGE_KEYS = frozenset({"store", "stores", "dir", "build_dir", "local_dir", "records", "llm_records", "root",
                          "shared", "sweep_dir"})
EXECUTION_KEYS = frozenset({"workers", "threads"})
TRACKING_KEYS = frozenset({"run_name", "tracked_groups", "headline"})
_LEFT_OUT = STORAGE_KEYS | EXECUTION_KEYS | TRACKING_KEYS


def _relocatable(node: Any, root: str, where: str, exclude: frozenset[str]) -> Any:
    if isinstance(node, dict):
        return {k: _relocatable(v, root, f"{where}.{k}" if where else str(k), exclude) for k, v in node.items()
                if k not in _LEFT_OUT and (f"{where}.{k}" if where else str(k)) not in exclude}
    if isinstance(node, list):
        return [_relocatable(v, root, where, exclude) for v in node]
    if isinstance(node, str) and root and (node == root or node.startswith(root + "/")):
        return "<checkout>" + node[len(root):]
    return node


def content_hash(cfg: DictConfig, include: Iterable[str], exclude: Iterable[str] = ()) -> str:
    """SHA-256 (first 12 hex) of the included nodes of ``cfg``; see the module docstring."""
    root = str(cfg.paths.root) if OmegaConf.select(cfg, "paths.root") else ""
    doc = {}
    for key in include:
        node = OmegaConf.select(cfg, key, throw_on_missing=True)
        doc[key] = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
    text = canonical_json(_relocatable(doc, root, "", frozenset(exclude)), normalise=False)
    return hashlib.sha256(text.encode()).hexdigest()[:12]
