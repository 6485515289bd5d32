"""Put this folder on PYTHONPATH to stall a subprocess's NMPC: every ``STALL_EVERY``-th solve sleeps
``STALL_MS`` milliseconds first, as a loaded machine would (the wall clock, not the arithmetic)."""

import os
import time

if os.environ.get("STALL_EVERY"):
    from pipeline.control import nmpc

    _every, _ms = int(os.environ["STALL_EVERY"]), float(os.environ["STALL_MS"])
    _solve, _calls = nmpc.NeuralMpc.solve, [0]

    def _stalled(self, *args, **kwargs):
        _calls[0] += 1
        if _calls[0] % _every == 0:
            time.sleep(_ms / 1e3)
        return _solve(self, *args, **kwargs)

    nmpc.NeuralMpc.solve = _stalled
