"""Offline reproduction pipeline for language-guided terrain-adaptive neural MPC.

Importing the package pins the math libraries' x86-64 code paths to AVX2 (before NumPy or torch
load): their vector kernels are chosen at run time by the CPU, and an AVX-512 path rounds
differently (NumPy's exp, torch's tanh and matmul gradients were seen to differ in the last bits),
so without the pin the same config trains another model and drives another trajectory on another
CPU. With it, every x86-64-v3 machine (AVX2 + FMA) runs the same kernels. A variable already set in
the environment is left as it is. It also registers the OmegaConf resolvers the configs in
``conf/`` and ``experiments/`` use.
"""

import hashlib
import os
import platform
from pathlib import Path

PINNED_ISA = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # NumPy's ufunc dispatch
    "ATEN_CPU_CAPABILITY": "avx2",                               # torch's own CPU kernels
    "MKL_CBWR": "AVX2",                                          # MKL (torch's BLAS): conditional reproducibility
    "ONEDNN_MAX_CPU_ISA": "AVX2",                                # oneDNN (torch's mkldnn ops)
    "OPENBLAS_CORETYPE": "Haswell",                              # OpenBLAS (NumPy's BLAS) kernels
}
if platform.machine().lower() in ("x86_64", "amd64"):
    for _name, _value in PINNED_ISA.items():
        os.environ.setdefault(_name, _value)
# MLflow's usage telemetry looks its endpoint up on every run: an offline run makes no network attempt
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

from omegaconf import OmegaConf  # noqa: E402 — after the pins

REPO_ROOT = Path(__file__).resolve().parents[1]

OmegaConf.register_new_resolver("repo_root", lambda: str(REPO_ROOT), replace=True)


def derived_seed(seed: int, name: str) -> int:
    """A seed of its own for each ``name`` (a terrain's search, say), still driven by the one ``seed``."""
    return (int(seed) * 1_000_003 + int(hashlib.sha256(str(name).encode()).hexdigest()[:8], 16)) % 2**31


OmegaConf.register_new_resolver("derived_seed", derived_seed, replace=True)
