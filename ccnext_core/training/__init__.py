"""Self-supervised training from rectified stereo pairs.

Holds: ``losses`` (photometric + smoothness terms), ``warping`` (view synthesis by disparity),
``augment``, ``datasets`` (``StereoPairs`` and the KITTI / DrivingStereo / folder / bag records),
``train`` (``ccnext-train``), ``distributed`` (``DistributedContext``, ``GlobalBatchNorm2d``),
``report`` (``TrainingReport``: log, curves, error maps), ``first_weights`` (the one-GPU recipe
behind ``scripts/gpu_train.sh``).

May import: every ``ccnext_core`` subpackage below it (``model``, ``stereo``, ``bags``, ``runtime``,
``scenes``, ``evaluation``); nothing imports ``training``.
"""
