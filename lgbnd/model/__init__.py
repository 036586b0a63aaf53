"""The learned dynamics (paper Sec. III-A to III-D): terrain and tool as particles, the RoI
proposer, the particle graph and its boundary-aware features, the GNN, the localized step and
rollouts; checkpoints and where to find them.

Data flows one way through the modules: ``terrain``, ``tool``, ``trajectory``, ``frames`` ->
``roi`` -> ``graph``, ``features`` -> ``gnn`` (``fused``: its compiled CPU kernels) ->
``dynamics`` (one localized step) -> ``rollout``. ``checkpoint`` saves and loads a model (and the
``heightmap_cnn`` baseline), ``models_dir`` finds the shipped ones, ``reference`` is the eager
step the fast path is checked against, ``machine`` reads the CPU's features.
"""
