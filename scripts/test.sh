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
# The agent's V4L2 source only compiles with its feature (bindings from
# libclang); this machine has no V4L2 device to run it, so building it is
# the check. Its own target folder keeps the default build feature-free.
cargo build --release --locked -p rhocap-agent --features v4l --target-dir target/v4l
cargo nextest run --release --locked --workspace --profile ci "$@"
