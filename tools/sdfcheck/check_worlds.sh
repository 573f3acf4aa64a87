#!/usr/bin/env bash
# `make sdfcheck`: install libsdformat12 if missing (as root, with apt), build tools/sdfcheck,
# generate the default world and randomized ones, and check them all (plus the committed
# deploy/worlds/default.sdf) with --expect-static. Exit status: the checker's.
# Usage: tools/sdfcheck/check_worlds.sh [VENV_BIN]   (default .venv/bin)
set -euo pipefail
cd "$(dirname "$0")/../.."
bin="${1:-.venv/bin}"

if ! command -v g++ >/dev/null || ! command -v pkg-config >/dev/null || ! pkg-config --exists sdformat12; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "sdfcheck: installing libsdformat-dev g++ pkg-config (apt)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsdformat-dev g++ pkg-config >/dev/null
  else
    echo "sdfcheck: needs libsdformat-dev, g++ and pkg-config (apt-get install -y libsdformat-dev g++ pkg-config as root)" >&2
    exit 1
  fi
fi

checker="$(bash tools/sdfcheck/build.sh)"
out=build/sdfcheck/worlds
rm -rf "$out" && mkdir -p "$out"
gen() { "$bin/skylane" world generate --log-level WARNING "$@"; }
gen --out "$out/default.sdf"
for seed in 1 2 3 4 5; do
  gen --randomize --seed "$seed" --out "$out/rand_$seed.sdf"
done
gen --randomize --seed 6 --height-range 25 --tree-jitter 8 --tree-count-range 0 60 --wind-range 0 12 \
    --out "$out/rand_6_wide.sdf"
gen --randomize --seed 7 --rows 3 --cols 3 --spacing 50 --out "$out/rand_7_grid3x3.sdf"
exec "$checker" --expect-static --quiet deploy/worlds/default.sdf "$out"/*.sdf
