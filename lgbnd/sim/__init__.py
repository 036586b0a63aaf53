"""Training-data generation with the SAPIEN simulator (optional extra ``lgbnd[sim]``).

* ``terrain_gen``: seeded diamond-square heightmaps.
* ``episode``: the SAPIEN bed (pour, settle), the kinematic scoop, episodes, quality filters.
* ``dataset``: shard writer, manifest, and ``WindowReader`` yielding training windows lazily.
* ``executor``: the SAPIEN bed as a planning executor (closed-loop tasks on real physics).
* ``beds``: default and bumpy beds, hole and moat targets (``lgbnd terrain``), numpy only.

The ``lgbnd simulate`` subcommand is ``lgbnd.cli.simulate``.
"""

from lgbnd.sim.dataset import WindowReader, build_manifest, default_data_dir

__all__ = ["WindowReader", "build_manifest", "default_data_dir"]
