"""A stand-in for llama-cpp-python where it is not installed: the server manager's tests start this module's
``server`` in a real subprocess (``python -m llama_cpp.server`` with the PYTHONPATH pointing here)."""

__version__ = "0.0.0-stand-in"
