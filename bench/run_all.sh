#!/usr/bin/env bash
# Every benchmark of the issue notes, one after the other, numbers into results/bench/*.json.
set -euo pipefail
cd "$(dirname "$0")/.."
S=.venv/bin/skylane
out=results/bench
mkdir -p $out
uptime
$S bench rtf --drones 1 3 --clock lockstep --zenoh-mode client peer --seconds 15 --json $out/rtf_lockstep.json
$S bench rtf --drones 1 3 --clock lockstep --variant default main per-vehicle --seconds 10 --json $out/rtf_lockstep_variants.json
$S bench rtf --drones 25 30 35 --clock realtime --variant default rt-batch2 --seconds 15 --json $out/rtf_realtime.json
$S bench latency --samples 1000 --json $out/latency.json
$S bench estop --trials 200 --json $out/estop.json
.venv/bin/python bench/zenoh_lockstep_ceiling.py --seconds 5 --json $out/zenoh_ceiling.json
.venv/bin/python bench/multihost_netns.py --seconds 10 --json $out/multihost.json || echo "multihost bench: not run (needs root for network namespaces)"
$S demo --work-dir runs/bench-demo --json $out/demo.json
uptime
