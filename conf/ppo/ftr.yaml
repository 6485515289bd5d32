# FTR-Bench's budget and network: `ppo=ftr` (opt-in, not part of `make run`: hours on 2 CPU cores;
# docs/experiments.md, "PPO at FTR-Bench's budget", has the measured rate).
defaults: [default, _self_]

total_steps: 1000000
net_arch: [512, 512, 512]
n_steps: 2048
batch_size: 512
