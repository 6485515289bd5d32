# Ray: `pip install -e '.[ray]'`, then `-m hydra/launcher=ray ...`. With `init.address: auto`
# jobs go to a running Ray cluster; null starts a local one.
_target_: hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher
ray:
  init:
    address: null
  remote:
    num_cpus: 2
