#!/usr/bin/env bash
# Lockstep RTF and setpoint latency with the guest's halt polling off (this VM's setting, 0 ns) and on,
# alternating, ROUNDS times; the original setting is restored on exit. Needs root (it writes
# /sys/module/haltpoll/parameters/guest_halt_poll_ns) and a guest with the haltpoll cpuidle driver.
#   bench/haltpoll_compare.sh OUT_DIR [ROUNDS] [POLL_NS]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: bench/haltpoll_compare.sh OUT_DIR [ROUNDS] [POLL_NS]}
rounds=${2:-3}
poll=${3:-200000}
knob=/sys/module/haltpoll/parameters/guest_halt_poll_ns
[ -w $knob ] || { echo "haltpoll_compare: $knob is not writable (root, haltpoll driver?)" >&2; exit 2; }
orig=$(cat $knob)
trap 'echo $orig > $knob' EXIT
mkdir -p "$out"
S=.venv/bin/skylane
for r in $(seq 1 "$rounds"); do
  for ns in 0 "$poll"; do
    echo "$ns" > $knob
    $S bench rtf --drones 3 --zenoh-mode peer --seconds 10 --json "$out/rtf-poll$ns-r$r.json" | awk '/^3 / && !n++' \
      | sed "s/^/poll_ns=$ns round $r: /"
    $S bench latency --samples 1000 --json "$out/latency-poll$ns-r$r.json" | awk 'tolower($0) ~ /^(zenoh|udp) /' \
      | sed "s/^/poll_ns=$ns round $r: /"
  done
done
echo "$orig" > $knob
.venv/bin/python bench/wakeup.py --json "$out/wakeup-poll$orig.json"
echo "$poll" > $knob
.venv/bin/python bench/wakeup.py --json "$out/wakeup-poll$poll.json"
