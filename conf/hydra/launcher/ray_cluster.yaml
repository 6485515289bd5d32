# A running Ray cluster: `pip install -e '.[ray]'` (hydra-ray-launcher; it pins cloudpickle==2.2.1),
# then `-m hydra/launcher=ray_cluster ...`. The plugin's own `hydra/launcher=ray` starts a local Ray instead.
defaults:
  - ray

ray:
  init:
    address: auto     # the cluster `ray start --head` runs (or RAY_ADDRESS)
    # the plugin (1.2.2) sets a 75 MB object store unless one is given, which ray.init refuses when it
    # joins a running cluster: null is "the cluster's own"
    object_store_memory: null
  remote:
    num_cpus: 2
