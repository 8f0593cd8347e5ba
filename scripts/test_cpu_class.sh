#!/usr/bin/env bash
# pytest as another x86 CPU class, under QEMU user-mode emulation (Debian's qemu-user):
#   bash scripts/test_cpu_class.sh haswell test/runtime/test_inference.py -q
#   bash scripts/test_cpu_class.sh haswell        # the hardware-sensitive tests (CPU_CLASS_TESTS), as CI
# Classes: haswell (AVX2 + FMA, no AVX-512: AMD Zen 1-3, Intel Haswell to Comet Lake) and native (this
# CPU, plain pytest). torch reads CPUID, which QEMU answers for the emulated CPU, so torch's probes
# (capability, oneDNN bf16) see that class; the run stops at once if they do not. QEMU 7.2 emulates up
# to AVX2, so the AVX-512 and AMX classes are checked on such hardware only (docs/DEVELOPMENT.md).
# Processes a test starts (installed ROS executables, spawned workers) run natively: QEMU user mode
# does not follow exec. Emulation is slow (torch's import alone takes ~30 s or more).
set -euo pipefail
cd "$(dirname "$0")/.."
# The tests whose outcome depends on what the CPU can run, with this CPU's own probes: precision
# choice, the fused fast path against the faithful network, the backend's precision tests, the
# benchmark's rows. The refusal tests simulate the CPU, so `make test` runs them on every class.
CPU_CLASS_TESTS=(test/runtime/test_hardware.py
                 test/runtime/test_inference.py::test_bf16_autocast_on_cpu
                 test/runtime/test_inference.py::test_bf16_on_cpu_runs_the_fused_copy_close_to_fp32
                 test/runtime/test_inference.py::test_auto_precision_follows_the_cpu
                 test/model/test_network.py::test_fast_inference_copy_matches_faithful_model
                 test/model/test_network.py::test_fast_inference_copy_in_bf16_is_close_to_faithful
                 test/model/test_network.py::test_fast_inference_copy_defaults_to_what_this_cpu_can_run
                 test/evaluation/test_bench.py::test_model_benchmark_runs_and_reports)
class="${1:-}"
[ $# -gt 0 ] && shift
[ $# -eq 0 ] && set -- -q "${CPU_CLASS_TESTS[@]}"
case "$class" in
    haswell)
        # Haswell less the features QEMU's TCG cannot emulate (else it warns about each one).
        cpu="Haswell,-pcid,-x2apic,-tsc-deadline,-hle,-invpcid,-rtm"
        capability=AVX2 ;;
    native)
        exec bash scripts/test.sh "$@" ;;
    *)
        echo "usage: scripts/test_cpu_class.sh haswell|native [pytest arguments]" >&2
        exit 2 ;;
esac
qemu="$(command -v qemu-x86_64 || command -v qemu-x86_64-static || true)"
if [ -z "$qemu" ]; then
    echo "error: qemu-x86_64 not found; install Debian's qemu-user (apt-get install qemu-user)" >&2
    exit 2
fi
# shellcheck source=ros_env.sh
source scripts/ros_env.sh
# The venv's ROS wheels re-exec Python once to set LD_LIBRARY_PATH; that exec would leave QEMU and
# run natively, so the path is computed here (natively) and the re-exec skipped.
LD_LIBRARY_PATH="$(.venv/bin/python -c 'import os; print(os.environ.get("LD_LIBRARY_PATH", ""))')"
export LD_LIBRARY_PATH _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
# test/conftest.py refuses to run if torch sees another capability (the emulation did not take).
export CCNEXT_EXPECT_CPU_CAPABILITY="$capability"
set +e
"$qemu" -cpu "$cpu" .venv/bin/python -m pytest -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "error: pytest collected no tests" >&2
    exit 1
fi
exit "$rc"
