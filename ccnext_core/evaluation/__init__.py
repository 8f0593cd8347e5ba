"""Scoring and timing: metrics, ``ccnext-eval``, statistics, figures, benchmarks, the GPU check.

Holds: ``metrics`` (AbsRel, RMSE, delta thresholds: pure functions), ``evaluate`` (``ccnext-eval``),
``stats`` (medians, Shapiro-Wilk, Wilcoxon + Bonferroni), ``pictures`` (colour bars, legends, depth
panels), ``bench`` (``ccnext-bench``), ``roofline`` (``count_macs``, ``matmul_peak``: the arithmetic
limit), ``gpucheck`` (GPU runtimes vs CPU fp32).

May import: ``model``, ``stereo``, ``bags``, ``runtime`` and ``scenes``; never ``training``.
"""
