"""Stage 1, oracle: SAC training (stable-baselines3), the policy zoo, and loading an oracle for labelling.

* Entry point: :func:`pplkit.oracle.train.train_oracle` (``pplkit oracle train``).
* Config: :class:`pplkit.oracle.config.TrainConfig` (also importable from :mod:`pplkit.oracle.train`).
* Output: a run folder whose ``zoo.json`` lists the milestone checkpoints and the oracle,
  read as :class:`pplkit.oracle.zoo.Zoo` (:func:`~pplkit.oracle.zoo.load_zoo`); record takes
  its behaviour policies from it and label its oracle (:func:`pplkit.oracle.zoo_models.load_oracle`).
* Critic refit (CPL): :func:`pplkit.oracle.refit.refit_zoo` (``pplkit oracle refit``, config
  :class:`pplkit.oracle.refit.RefitConfig`) writes a new zoo whose oracle's critics are fitted
  to recorded rollouts (:mod:`~pplkit.oracle.transitions`, :mod:`~pplkit.oracle.critic_fit`).

The package imports no later stage. This ``__init__`` imports nothing, so the light modules
(:mod:`~pplkit.oracle.zoo`) do not pull in stable-baselines3.
"""
