#!/usr/bin/env bash
# What the window (--view) costs the frame loop: reconstructs CAPTURE on the
# GPU backend RUNS times in each of three ways, alternating: no window; the
# window on the reconstruction's device (--view-device shared); the window on a
# device of its own (--view-device own, the path before the two
# shared one). The window runs free (no --screenshots, which would hold the
# loop in lockstep with it); once the outputs are written it is closed with
# Ctrl-C. Prints, per run, the frame loop's wall time per frame (from the
# first frame's line to the last's: everything, the GPU's asynchronous work
# and the snapshots included) and report.json's mean ingest + reconstruct
# milliseconds (the loop's own submissions, neither of those).
#
#   target/release/rhocap-tools synth --scene concave --out /tmp/c \
#       --atlas-size 512 --frames 12 --image-width 1280 --image-height 1024
#   scripts/view-cost.sh /tmp/c 3 [extra reconstruct flags...]
#
# Needs Xvfb (scripts/setup.sh installs it) and target/release/rhocap.
set -euo pipefail
cd "$(dirname "$0")/.."
capture="${1:?usage: scripts/view-cost.sh CAPTURE [RUNS] [reconstruct flags...]}"
runs="${2:-3}"
shift $(($# >= 2 ? 2 : 1))
export WGPU_BACKEND="${WGPU_BACKEND:-vulkan}"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$(mktemp -d)}"
rhocap="${RHOCAP:-$PWD/target/release/rhocap}"
work="$(mktemp -d)"
display=":$((90 + RANDOM % 100))"
Xvfb "$display" -screen 0 1600x1000x24 -nolisten tcp >/dev/null 2>&1 &
xvfb=$!
trap 'kill "$xvfb" 2>/dev/null; rm -rf "$work"' EXIT
sleep 1

# One run: prints "per-frame-ms loop-ms window-device".
one() {
  local mode="$1" out="$work/out" log="$work/log"
  shift
  rm -rf "$out"
  local view=() env=()
  case "$mode" in
    none) ;;
    shared) view=(--view --view-device shared) ;;
    own) view=(--view --view-device own) ;;
  esac
  : >"$out.txt"
  env "${env[@]}" DISPLAY="$display" "$rhocap" reconstruct "$capture" --out "$out" \
    --backend gpu "${view[@]}" "$@" >"$out.txt" 2>&1 &
  local pid=$!
  : >"$log"
  # Time-stamp each line; close the window once the outputs are written.
  tail -n +1 -f --pid="$pid" "$out.txt" | while IFS= read -r line; do
    printf '%s %s\n' "$(date +%s.%N)" "$line" >>"$log"
    if [[ "$line" == *"press Ctrl-C to exit"* ]]; then
      kill -INT "$pid"
    fi
  done
  wait "$pid"
  local frames first last
  frames=$(grep -c ' frame [0-9]*/[0-9]* ' "$log")
  first=$(grep -m1 ' frame [0-9]*/[0-9]* ' "$log" | cut -d' ' -f1)
  last=$(grep ' frame [0-9]*/[0-9]* ' "$log" | tail -1 | cut -d' ' -f1)
  python3 - "$out/report.json" "$frames" "$first" "$last" "$mode" <<'EOF'
import json, sys
r = json.load(open(sys.argv[1]))
frames, first, last, mode = int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
m = r["mean_frame_millis"]
wall = (last - first) / max(frames - 1, 1) * 1e3
print(f"{mode:7s} {wall:8.1f} ms/frame wall   {m['ingest'] + m['reconstruct']:7.1f} ms ingest+reconstruct   window: {r.get('window_device', '-')}")
EOF
}

for run in $(seq "$runs"); do
  for mode in none shared own; do
    one "$mode" "$@"
  done
done
