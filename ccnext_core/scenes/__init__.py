"""Synthetic stereo with exact ground truth.

Holds: ``sample`` (the seeded scenes behind ``bags/``: ``SceneConfig``, ``render_frame``,
``write_sample_bag``), ``flyingthings`` (FlyingThings3D-like pretraining pairs ray cast in numpy:
``ccnext-synth``, ``SynthConfig``, ``SyntheticPairs``).

May import: ``stereo``, ``bags`` and ``ccnext_core.errors``.
"""
