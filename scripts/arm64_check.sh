#!/usr/bin/env bash
# ARM64 check under emulation: runs scripts/arm64_check.py natively (x86 .venv) and under qemu-aarch64
# (an arm64 Debian userland + the aarch64 wheels from PyPI), then compares the two. Exits non-zero on a
# mismatch. The emulated environment is built once under $CCNEXT_ARM64_CACHE (default
# ${XDG_CACHE_HOME:-$HOME/.cache}/ccnext_ros/arm64, outside the repo) and reused while its pins match.
#
# No binfmt_misc: every arm64 binary is started by `qemu-aarch64-static -L ROOTFS`, so the host's kernel
# setup is left alone; debootstrap runs its first stage only and the .debs are unpacked with dpkg-deb
# (the second stage would need binfmt_misc; a python interpreter needs no maintainer scripts).
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
CACHE="${CCNEXT_ARM64_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ccnext_ros/arm64}"
SUITE=bookworm
MIRROR=http://deb.debian.org/debian
# torch 2.10.0 is the newest aarch64 torch on PyPI that is a CPU build: from 2.11 on PyPI's aarch64
# wheels are CUDA builds that require the nvidia-* / cuda-toolkit wheels (GBs). pip resolves markers
# for the host, not the --platform, so every dependency is listed and installed with --no-deps.
WHEELS=(torch==2.10.0 filelock==4.6.1 typing_extensions==4.16.0 sympy==1.14.0 mpmath==1.3.0
        networkx==3.6.1 Jinja2==3.1.6 MarkupSafe==3.0.4 fsspec==2026.9.0
        numpy==2.4.6 opencv-python-headless==5.1.0.95 PyYAML==6.0.5
        rosbags==0.11.9 apsw==3.55.0.0 backports.zstd==1.9.0 lz4==4.4.5 ruamel.yaml==0.19.1)

say() { echo "arm64_check: $*"; }
fail() { echo "error: $*" >&2; exit 1; }
elapsed() { echo "$(( $(date +%s) - $1 )) s"; }
t0=$(date +%s)

# 1. Host tools (a fresh Debian machine has none of them).
if ! command -v qemu-aarch64-static >/dev/null || ! command -v debootstrap >/dev/null; then
    [ "$(id -u)" = 0 ] || fail "qemu-aarch64-static and debootstrap are missing; run: sudo apt-get install qemu-user-static debootstrap"
    say "installing qemu-user-static and debootstrap"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq qemu-user-static debootstrap >/dev/null
fi
[ -x "$REPO/.venv/bin/python" ] || bash "$REPO/scripts/setup.sh"
mkdir -p "$CACHE"

# 2. arm64 Debian userland with python3.11 (matches the cp311 wheels).
ROOTFS="$CACHE/rootfs-$SUITE"
if [ ! -f "$ROOTFS/.ready" ]; then
    say "building the arm64 $SUITE userland in $ROOTFS"
    rm -rf "$ROOTFS.tmp"
    debootstrap --foreign --arch=arm64 --variant=minbase --include=python3,libstdc++6 \
        "$SUITE" "$ROOTFS.tmp" "$MIRROR" > "$CACHE/debootstrap.log" 2>&1 \
        || fail "debootstrap failed; see $CACHE/debootstrap.log"
    for deb in "$ROOTFS.tmp"/var/cache/apt/archives/*.deb; do dpkg-deb -x "$deb" "$ROOTFS.tmp"; done
    rm -rf "$ROOTFS.tmp"/var/cache/apt/archives/*.deb "$ROOTFS"
    touch "$ROOTFS.tmp/.ready"
    mv "$ROOTFS.tmp" "$ROOTFS"
fi

# 3. The aarch64 wheels, rebuilt when the pins change.
SITE="$CACHE/site"
want=$(printf '%s\n' "${WHEELS[@]}" | sha256sum | cut -d' ' -f1)
if [ "$(cat "$SITE/.pins" 2>/dev/null)" != "$want" ]; then
    say "installing the aarch64 wheels into $SITE"
    rm -rf "$SITE.tmp" "$SITE"
    "$REPO/.venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps --no-compile \
        --target "$SITE.tmp" --platform manylinux_2_28_aarch64 --only-binary=:all: \
        --python-version 3.11 --implementation cp --abi cp311 "${WHEELS[@]}"
    echo "$want" > "$SITE.tmp/.pins"
    mv "$SITE.tmp" "$SITE"
fi
say "environment ready ($(elapsed "$t0"))"

# 4. The check, natively and emulated, on the same seeded inputs and the sample bag.
RESULTS="$CACHE/results"
rm -rf "$RESULTS"
t1=$(date +%s)
(cd "$REPO" && .venv/bin/python scripts/arm64_check.py run "$RESULTS/x86_64") || fail "the native run failed"
say "native run $(elapsed "$t1")"
t2=$(date +%s)
(cd "$REPO" && PYTHONPATH="$SITE:$REPO" PYTHONNOUSERSITE=1 \
    qemu-aarch64-static -L "$ROOTFS" "$ROOTFS/usr/bin/python3.11" scripts/arm64_check.py run --repeats 1 "$RESULTS/aarch64") \
    || fail "the emulated aarch64 run failed"
say "emulated run $(elapsed "$t2") (qemu-aarch64 on $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
status=0
"$REPO/.venv/bin/python" "$REPO/scripts/arm64_check.py" compare "$RESULTS/x86_64" "$RESULTS/aarch64" || status=$?
say "total $(elapsed "$t0")"
exit "$status"
