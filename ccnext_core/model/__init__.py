"""The CCNeXt network: one module per paper concept, assembled by ``network``.

Holds: ``config`` (``CCNeXtConfig``, ``GeometricWindow``), ``convnext`` (ConvNeXt-Pico encoder with the
bottleneck stem), ``attention`` (windowed epipolar cross-attention: dense oracle + banded fast path),
``decoder`` (ICEP decoder, single and dual, intra-skip blocks), ``network`` (``CCNeXt``,
``to_single_view``, ``fast_inference_copy``), ``fastpath`` (eval-only fused modules: ``fuse_for_inference``),
``convention`` (``DisparityConvention``, ``sigmoid_to_disparity``), ``checkpoint`` (``load_model``,
``save_model``: project checkpoints and the authors' release files).

May import: ``ccnext_core.errors`` only (no other subpackage). Modules are imported by full path
(``from ccnext_core.model.network import CCNeXt``); nothing is re-exported here, so importing the
package costs nothing.
"""
