#!/usr/bin/env bash
# Installs what rhocap needs on a fresh Debian machine (idempotent): C and
# C++ compilers for -sys crates, the Vulkan loader and Mesa's lavapipe (a CPU
# Vulkan driver, so the GPU backend and its tests run without a GPU),
# libclang for the agent's V4L2 bindings (feature `v4l`) and Aravis for its
# GenICam source (feature `aravis`, tested on Aravis's fake camera by
# scripts/test.sh), cargo-nextest for the test runner, and Node.js with the
# Khronos glTF-Validator (scripts/gltf-validator) for the export test, and
# Xvfb with the X libraries for the viewer's screenshot test.
set -euo pipefail

need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(build-essential)
# meshoptimizer (the shadow maps' simplified caster) is C++.
command -v c++ >/dev/null 2>&1 || need_apt+=(g++)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
[ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] || [ -e /usr/share/vulkan/icd.d/lvp_icd.aarch64.json ] || need_apt+=(mesa-vulkan-drivers)
ldconfig -p 2>/dev/null | grep -q 'libvulkan.so.1' || need_apt+=(libvulkan1)
compgen -G '/usr/lib/llvm-*/lib/libclang.so' >/dev/null || need_apt+=(libclang-dev)
pkg-config --exists aravis-0.8 2>/dev/null || need_apt+=(libaravis-dev libusb-1.0-0-dev)
command -v arv-fake-gv-camera-0.8 >/dev/null 2>&1 || need_apt+=(aravis-tools)
# Node.js runs the Khronos glTF-Validator on the export test's .glb.
command -v node >/dev/null 2>&1 || need_apt+=(nodejs)
command -v npm >/dev/null 2>&1 || need_apt+=(npm)
# The viewer's screenshot test: a virtual X display, and the X libraries
# winit loads at run time (x11-dl, xkbcommon-dl).
command -v xvfb-run >/dev/null 2>&1 || need_apt+=(xvfb xauth)
for lib in libX11.so.6 libX11-xcb.so.1 libXcursor.so.1 libXrandr.so.2 libXi.so.6 libxkbcommon-x11.so.0; do
  if ! ldconfig -p 2>/dev/null | grep -q "$lib"; then
    need_apt+=(libx11-6 libx11-xcb1 libxcursor1 libxrandr2 libxi6 libxkbcommon-x11-0)
    break
  fi
done
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

if ! command -v cargo >/dev/null 2>&1; then
  echo "rhocap needs a Rust toolchain (cargo); install it with rustup first" >&2
  exit 1
fi

if ! cargo nextest --version >/dev/null 2>&1; then
  cargo install --locked cargo-nextest
fi

# The glTF-Validator, at the version package-lock.json pins.
validator_dir="$(dirname "$0")/gltf-validator"
if [ ! -e "$validator_dir/node_modules/gltf-validator/package.json" ]; then
  npm ci --prefix "$validator_dir" --no-audit --no-fund --loglevel=error
fi
