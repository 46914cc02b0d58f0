#!/usr/bin/env bash
# The main job: synthesize the ground-truth scenes, reconstruct them with the
# CPU reference, print the error tables and where the outputs are.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export WGPU_BACKEND="${WGPU_BACKEND:-vulkan}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
cargo run --release --locked -p rhocap-tools -- demo "$@"
