"""Offline reproduction pipeline for language-guided terrain-adaptive neural MPC.

Importing the package pins the math libraries' x86-64 code paths (before NumPy or torch load): their
vector kernels are chosen at run time by the CPU, and another path rounds differently (NumPy's exp,
torch's tanh and matmul gradients were seen to differ in the last bits between AVX-512 and AVX2), so
without the pin the same config trains another model and drives another trajectory on another CPU.
NumPy, OpenBLAS, oneDNN and torch's own kernels are pinned to AVX2. MKL (torch's BLAS) honours an
ISA branch only on Intel CPUs; on AMD ones it falls back to its automatic branch (measured: an EPYC
gave the same bits for MKL_CBWR=AVX2, AVX and AUTO, and another model than an Intel CPU), so it runs
its ``COMPATIBLE`` branch, the one Intel documents as reproducible on Intel and compatible CPUs alike
(SSE2 without approximate reciprocals; torch's float GEMMs run ~1.8× slower). With these, every
x86-64-v3 machine (AVX2 + FMA), Intel or AMD, runs the same kernels. A variable already set in
the environment is left as it is. It also registers the OmegaConf resolvers the configs in
``pipeline/conf/`` use (the configs travel inside the package, so a wheel install runs every stage).
"""

import hashlib
import os
import platform
from pathlib import Path

PINNED_ISA = {
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # NumPy's ufunc dispatch
    "ATEN_CPU_CAPABILITY": "avx2",                               # torch's own CPU kernels
    "MKL_CBWR": "COMPATIBLE",                                    # MKL (torch's BLAS): the vendor-neutral CNR branch
    "ONEDNN_MAX_CPU_ISA": "AVX2",                                # oneDNN (torch's mkldnn ops)
    "OPENBLAS_CORETYPE": "Haswell",                              # OpenBLAS (NumPy's BLAS) kernels
}
if platform.machine().lower() in ("x86_64", "amd64"):
    for _name, _value in PINNED_ISA.items():
        os.environ.setdefault(_name, _value)
# MLflow's usage telemetry looks its endpoint up on every run: an offline run makes no network attempt
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

from omegaconf import OmegaConf  # noqa: E402 — after the pins

# The configs: conf/ and experiments/ at the checkout's top level (conf/experiment links to experiments/); a wheel
# carries them inside the package as pipeline/conf and pipeline/conf/experiment (pyproject's package-dir).
_INSTALLED_CONF = Path(__file__).resolve().parent / "conf"
CONF_DIR = _INSTALLED_CONF if _INSTALLED_CONF.is_dir() else Path(__file__).resolve().parents[1] / "conf"


def _work_root() -> Path:
    """Where outputs, stores, tracking and the cache live: ``$LGNMPC_ROOT``, else the checkout this package
    sits in (an editable install), else the current directory (a wheel install)."""
    if os.environ.get("LGNMPC_ROOT"):
        return Path(os.environ["LGNMPC_ROOT"]).resolve()
    checkout = Path(__file__).resolve().parents[1]
    return checkout if (checkout / "pyproject.toml").is_file() else Path.cwd().resolve()


WORK_ROOT = _work_root()

OmegaConf.register_new_resolver("work_root", lambda: str(WORK_ROOT), replace=True)


def derived_seed(seed: int, name: str) -> int:
    """A seed of its own for each ``name`` (a terrain's search, say), still driven by the one ``seed``."""
    return (int(seed) * 1_000_003 + int(hashlib.sha256(str(name).encode()).hexdigest()[:8], 16)) % 2**31


OmegaConf.register_new_resolver("derived_seed", derived_seed, replace=True)
