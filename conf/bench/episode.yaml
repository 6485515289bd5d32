# Where one control job's wall time goes (timing.json of each job): a single run in a fresh process, and the
# jobs of a 2-worker joblib multirun (hydra/launcher=local_parallel). The job is the paper's climb.
name: episode
controller: nmpc_fixed
terrain: stairs_up
overrides: []          # more overrides for every job, e.g. bench.overrides="['sim.timeout_s=5']"
multirun_jobs: 6        # repeats 0…5 on 2 workers: 2 first jobs (process start) and 4 later ones
target_overhead: 0.5    # everything but the episode loop, × the loop, for a later job in the multirun
target_recording: 0.10  # the recording's share of the loop
