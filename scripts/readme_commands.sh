#!/usr/bin/env bash
# Runs every shell command of README.md's ```sh blocks exactly as written, from the repository
# root, except `cargo test` (CI runs it on its own), and fails when one fails or when the README
# has none. Outputs the commands write (matches.json, matches.png) are removed afterwards.
set -euo pipefail
cd "$(dirname "$0")/.."
mapfile -t commands < <(awk '/^```sh$/ {inside = 1; next} /^```$/ {inside = 0} inside && !/^#/ && NF' README.md)
if [ "${#commands[@]}" -eq 0 ]; then
  echo "README.md has no sh commands" >&2
  exit 1
fi
ran=0
for c in "${commands[@]}"; do
  case "$c" in
    "cargo test"*) echo "(skipped here, CI runs it: $c)"; continue ;;
  esac
  echo "+ $c"
  bash -euo pipefail -c "$c"
  ran=$((ran + 1))
done
test -s matches.json && test -s matches.png
rm -f matches.json matches.png
echo "ran $ran README commands"
