# 5k samples on 2 worker processes (data.samples, data.workers); target ≤ 60 s wall.
name: datagen
target_s: 60.0
