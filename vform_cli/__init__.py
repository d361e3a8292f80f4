"""The ``vform`` command: thin argument parsing over vform_env, controllers and baselines."""
