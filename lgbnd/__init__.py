"""L-GBND: Localized Graph-Based Neural Dynamics for terrain manipulation.

Data flows one way: terrain (``terrain``) and tool motion (``tool``, ``trajectory``)
-> region of interest (``roi``) -> particle graph (``graph``, ``features``) -> GNN
(``gnn``) -> localized step (``dynamics``) -> rollouts (``rollout``) -> planning (``planner``:
``plan_scene``, ``plan_result``, ``mppi``, ``plan_tasks``, ``heuristic``). Weights live in
checkpoints (``checkpoint``, found by ``models_dir``); shared types in ``lgbnd_types``. The
planning service (``lgbnd_service``, the ``service`` extra) builds on this package, never the
other way round.
"""

__version__ = "0.1.0"
