# PPO baseline (stable-baselines3) on lgnmpc/TrackedRobot-v0 (ppo.gym: FTR-Bench's action, observation
# and reward). Hyper-parameters after FTR-Bench, the network and the step budget sized for 2 CPU cores.
total_steps: 100000         # the step budget (FTR-Bench: millions, on a GPU simulator); ~12 min on one core
terrains: ${data.terrains}  # one env per terrain, geometry randomised as in data generation
n_steps: 1024               # rollout length per env (3 envs → 3072 samples per update)
batch_size: 256
n_epochs: 10
learning_rate: 3.0e-4
gamma: 0.99
gae_lambda: 0.95
clip_range: 0.2
target_kl: 0.02             # early stop of an update's epochs (FTR-Bench adapts lr on the KL)
ent_coef: 0.0
net_arch: [256, 256]        # FTR-Bench: 3 × 512
checkpoint_every: 25000     # steps
store: ${paths.root}/.models/ppo   # policies by config hash, found again by controller=ppo
gym:                       # the env, pipeline/sim/gym_env.py (the RL baseline's task, not the simulator's)
  action: flippers         # flippers: [ω_f, ω_r] at a fixed speed (FTR-Bench) | full: [v, ω_f, ω_r]
  speed: 0.30              # fixed forward speed in `flippers` mode (m/s)
  reward: {progress: 10.0, stall: 0.1, stall_dx: 0.005, pitch: 1.0, roll: 1.0, rates: 0.05, goal: 100.0,
           rollover: 50.0}
