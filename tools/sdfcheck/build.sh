#!/usr/bin/env bash
# Build tools/sdfcheck/sdfcheck (libsdformat12) into build/sdfcheck/ (git-ignored).
# Needs: apt-get install -y libsdformat-dev g++ pkg-config  (`make sdfcheck` does that as root).
# Usage: tools/sdfcheck/build.sh [OUT_DIR]   -> prints the path of the binary
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/../../build/sdfcheck}"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
pkg-config --exists sdformat12 || { echo "sdfcheck: pkg-config finds no sdformat12 (apt-get install libsdformat-dev)" >&2; exit 3; }
bin="$out/sdfcheck"
if [ ! -x "$bin" ] || [ "$here/sdfcheck.cc" -nt "$bin" ] || [ "$0" -nt "$bin" ]; then
  # shellcheck disable=SC2046
  ${CXX:-g++} -O0 -Wall -Wextra -o "$bin.tmp" "$here/sdfcheck.cc" $(pkg-config --cflags --libs sdformat12)
  mv "$bin.tmp" "$bin"
fi
echo "$bin"
