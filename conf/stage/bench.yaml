# Benchmarks: `stage=bench bench=<name>` prints a table and writes metrics.json.
name: bench
