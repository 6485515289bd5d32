# @package _global_
# CI scale: every stage shrunk so the whole chain runs in minutes on 2 cores. Tests and CI use it.
bench:
  repeats: 2
  compose_repeats: 3
