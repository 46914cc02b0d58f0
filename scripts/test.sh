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
cargo nextest run --release --locked --workspace --profile ci "$@"
