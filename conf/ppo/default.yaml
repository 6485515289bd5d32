# PPO baseline (stable-baselines3) on lgnmpc/TrackedRobot-v0 (ppo.gym: FTR-Bench's action, observation
# and reward). Hyper-parameters after FTR-Bench; the network and the step budget sized for 2 CPU cores
# (FTR-Bench: 3 × 512, millions of steps on a GPU simulator; that budget is `ppo=ftr`).
defaults:
  - /terrain@terrains.block: block
  - /terrain@terrains.stairs_up: stairs_up
  - /terrain@terrains.stairs_down: stairs_down
  - /terrain@held_out.block: block
  - /terrain@held_out.stairs_up: stairs_up
  - /terrain@held_out.stairs_down: stairs_down
  - _self_

total_steps: 100000         # the step budget; ~15–20 min on 2 cores (the envs in a process each)
n_steps: 1024               # rollout length per env (3 envs → 3072 samples per update)
batch_size: 256
n_epochs: 10
learning_rate: 3.0e-4
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.2
target_kl: 0.02             # early stop of an update's epochs (FTR-Bench adapts lr on the KL)
ent_coef: 0.0
net_arch: [256, 256]
checkpoint_every: 25000     # steps
store: ${paths.root}/.models/ppo   # policies by config hash, found again by controller=ppo
terrains:                   # one training env per terrain, geometry drawn per episode
  block: {randomize: {height: [0.10, 0.20]}}
  stairs_up: {randomize: {riser: [0.15, 0.20], tread: [0.28, 0.30]}}
  stairs_down: {randomize: {riser: [0.15, 0.20], tread: [0.28, 0.30]}}
held_out:                   # evaluation geometry outside every training draw (riser, tread, height)
  block: {height: 0.25}
  stairs_up: {riser: 0.22, tread: 0.26}
  stairs_down: {riser: 0.22, tread: 0.26}
evaluation:                 # after training: PPO, a uniform random policy and the geometric controller
  episodes: 4               # per terrain and geometry set, the same env seeds for every policy
  workers: 2                # episode processes
gym:                       # the env, pipeline/sim/gym_env.py (the RL baseline's task, not the simulator's)
  action: flippers         # flippers: [ω_f, ω_r] at a fixed speed (FTR-Bench) | full: [v, ω_f, ω_r]
  speed: 0.30              # fixed forward speed in `flippers` mode (m/s)
  reward:                  # FTR-Bench's crossing task, per control step (gym_env.py's docstring)
    stall: 0.2
    stall_steps: 5
    stall_dx: 1.0e-3       # m advanced over stall_steps steps
    height: 2.0
    pitch: 0.5
    pitch_deg: {default: 30.0, stairs_up: 45.0}
    roll: 0.5
    rates: [0.1, 0.2, 0.1] # roll, pitch, yaw rate
    goal: 100.0
    rollover: 50.0
