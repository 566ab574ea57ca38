"""DVMPC (Hirose et al., "Deep Visual MPC-Policy Learning for Navigation", RA-L 2019): the
baseline of the paper's every table, trained on the same shards as the ExAug policies.

Three networks, trained one after the other on the raw views of one dataset (the source
camera's shards, GS in the paper):

* :class:`~exaug.trainer.dvmpc.networks.Predictor` (VUNet-like): the current image and N_s
  virtual velocity commands -> the N_s future images;
* :class:`~exaug.trainer.dvmpc.networks.Traversability` (GONet-like): an image -> the
  probability that the space ahead of the robot that sees it is free;
* :class:`~exaug.trainer.dvmpc.networks.PoliNet`: the current and subgoal images -> N_s
  commands, trained through the two frozen networks with the MPC objective
  (:mod:`exaug.trainer.dvmpc.losses`).

:class:`~exaug.trainer.dvmpc.networks.DVMPCPolicy` wraps the three with the calling
convention of :class:`exaug.trainer.policy.Policy`, so the offline evaluation and the
closed-loop navigator run it unchanged (:func:`exaug.trainer.loading.load_policy` dispatches on the checkpoint's
``kind``).  Training: :mod:`exaug.trainer.dvmpc.train`.
"""
