"""L-GBND: Localized Graph-Based Neural Dynamics for terrain manipulation.

Data flows one way: terrain (``terrain``) and tool motion (``tool``, ``trajectory``)
-> region of interest (``roi``) -> particle graph (``graph``, ``features``) -> GNN
(``gnn``) -> localized step (``dynamics``) -> rollouts (``rollout``). Weights live in
checkpoints (``checkpoint``); shared wire types in ``lgbnd_types``.
"""

__version__ = "0.1.0"
