"""Benchmarks behind ``stage=bench bench=<name>`` (see ``pipeline.stages.bench``)."""
