#!/usr/bin/env bash
# Every test: unit, end to end, architecture invariants, and the
# hardware-in-the-loop group (real binaries), in release mode because the
# reference reconstruction and the synthesis are ray-tracing loops.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# GPU tests run on Vulkan (lavapipe where there is no GPU). Naming the
# backend keeps a run from silently testing something else.
export WGPU_BACKEND="${WGPU_BACKEND:-vulkan}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
# The HIL tests run the real binaries: build them first.
cargo build --release --locked --workspace --bins
# The agent's device sources, in a target folder of their own so the
# default build stays feature-free: V4L2 (bindings from libclang; no device
# here, so compiling it is the check) and GenICam, whose tests stream from
# Aravis's fake camera.
cargo nextest run --release --locked -p rhocap-agent --features v4l,aravis \
  --target-dir target/devices --profile ci
# The GenICam HIL test (hil-tests/tests/genicam.rs) runs that agent against
# rhocap-gige-scene, a GigE Vision camera filming a recording: both from
# target/devices.
cargo build --release --locked -p rhocap-agent -p rhocap-hil-tests \
  --features rhocap-agent/v4l,rhocap-agent/aravis,rhocap-hil-tests/aravis \
  --bins --target-dir target/devices
cargo nextest run --release --locked --workspace --profile ci "$@"
