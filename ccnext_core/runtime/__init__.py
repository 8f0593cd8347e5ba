"""Running the network on a machine: the disparity backend, precision choice, exported runtimes.

Holds: ``backend`` (``CCNeXtBackend``: images in, disparity px at image resolution out), ``hardware``
(``cpu_info``, ``choose_precision``: what this CPU can run and what is fast), ``export``
(``ccnext-export``: ``export_onnx``, ``cached_onnx``, the cache folder ``cache_dir``), ``exported``
(ONNX Runtime / OpenVINO runners with the torch model's call contract: ``build_exported``,
``time_runners``), ``quantize`` (int8 static quantization calibrated on a bag), ``memory``
(``retain_freed_memory``: a forward's freed blocks kept for the next one, set by every CPU backend;
``release_freed_memory``: freed memory back to the system after a lifecycle cleanup),
``isolated`` (``ChildProcessBackend``: a backend in a child process, whose memory a close gives back,
killed and replaced when it stalls past its ``ComputeDeadline``: ``BackendStalledError``),
``threadbound`` (``ThreadBoundBackend``: a backend built and run in one thread of its own, so that
torch's OpenMP keeps one thread team).

May import: ``model``, ``stereo`` and ``bags`` (int8 calibration reads its pairs from a recorded bag;
``bags`` itself sits below and imports only ``stereo``), and ``ccnext_core.errors``.
"""
