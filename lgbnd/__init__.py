"""L-GBND: Localized Graph-Based Neural Dynamics for terrain manipulation.

The parts of the method, each a subpackage that imports only those listed before it:

* ``lgbnd.model``: terrain and tool as particles -> region of interest -> particle graph and
  its boundary-aware features -> GNN -> one localized step -> rollouts; checkpoints.
* ``lgbnd.plan``: the scene and its one score, MPPI over trajectory families, the DP heuristic,
  the receding-horizon task loop (``from lgbnd.plan import plan_mppi, ...``).
* ``lgbnd.sim``: training data from SAPIEN, and SAPIEN as a planning executor.
* ``lgbnd.learn``: training, fine-tuning, held-out and closed-loop evaluation.
* ``lgbnd.cli``: the ``lgbnd`` command.

Shared types live in ``lgbnd_types``. The planning service (``lgbnd_service``, the ``service``
extra) builds on this package and adds its commands to ``lgbnd`` through entry points; this
package never imports it.
"""

__version__ = "0.1.0"
