#!/usr/bin/env bash
# Before/after of `skylane bench rtf` for two commits, measured side by side: alternating runs of
# git worktrees of each (shared, noisy machines: compare within one session, not across days).
# Usage: bench/compare_commits.sh BASE HEAD OUTDIR ROUNDS [rtf args...]
#   e.g. bench/compare_commits.sh b25926b HEAD /tmp/ab 3 --drones 3 1 --seconds 10
set -euo pipefail
cd "$(dirname "$0")/.."
base=$1 head=$2 out=$3 rounds=$4
shift 4
mkdir -p "$out"
py="$PWD/.venv/bin/python"
for name in base head; do
  rev=$([ $name = base ] && echo "$base" || echo "$head")
  dir="$out/wt-$name"
  [ -d "$dir" ] || git worktree add -f --detach "$dir" "$rev" >/dev/null
done
for r in $(seq 1 "$rounds"); do
  for name in base head; do
    (cd "$out/wt-$name" && PYTHONPATH="$out/wt-$name" "$py" -m services.cli bench rtf "$@" \
      --json "$out/$name-$r.json" > "$out/$name-$r.txt" 2>&1)
    echo "$name round $r:"; grep -E ' (lockstep|realtime) ' "$out/$name-$r.txt" | sort -u
  done
done
for name in base head; do git worktree remove --force "$out/wt-$name"; done
