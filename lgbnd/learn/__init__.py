"""Learning and evaluation: ``training`` (the recipe), ``finetune`` (Chamfer + EMD on observed
clouds), ``evaluation`` (held-out windows and episodes against the trivial baselines) and
``closed_loop`` (planning tasks executed in SAPIEN). Builds on ``lgbnd.model``, ``lgbnd.plan``
and ``lgbnd.sim``; nothing below imports it.
"""
