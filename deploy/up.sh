#!/usr/bin/env bash
# Start the whole stack on this machine (hub, physics, autopilots, safety, recorder, policy,
# control plane). Extra arguments go to `skylane up`, e.g. `deploy/up.sh --drones 5`.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/skylane up --config deploy/local.json "$@"
