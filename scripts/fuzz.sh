#!/usr/bin/env bash
# Builds the fuzz targets of fuzz/ with libFuzzer on stable Rust and runs each for a while.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]     (default: 60 s, every target)
#
# Each target starts from a scratch copy of its committed seed corpus (fuzz/corpus/<target>/),
# so the committed corpus never grows; the grown corpus of the run is left in
# fuzz/target/corpus/<target>/ and any crash, hang (> 1 s per input) or out-of-memory input
# (> 1 GiB) in fuzz/artifacts/<target>/. Exits non-zero when any target fails.
# Environment: FUZZ_ARGS adds libFuzzer flags (e.g. FUZZ_ARGS="-runs=10000000");
# FUZZ_JOBS=N runs N workers per target (libFuzzer -fork=N).
set -euo pipefail
cd "$(dirname "$0")/../fuzz"

seconds=${1:-60}
shift || true
all=(torch_checkpoint safetensors_weights features_file image_decode correspondences_csv batch_jsonl pairs_file model_config)
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=("${all[@]}")

# What `cargo fuzz build` passes, minus the sanitizer (which needs nightly): SanitizerCoverage's
# inline 8-bit counters, PC table and comparison tracing give libFuzzer its coverage feedback;
# `--cfg fuzzing`, debug assertions and overflow checks as cargo-fuzz sets them. `--target` keeps
# build scripts and proc macros uninstrumented.
host=$(rustc -vV | sed -n 's/^host: //p')
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares -Cllvm-args=-sanitizer-coverage-stack-depth \
--cfg fuzzing -Cdebug-assertions -Coverflow-checks"
bins=()
for t in "${targets[@]}"; do bins+=(--bin "$t"); done
cargo build --locked --release --target "$host" "${bins[@]}"

failed=()
for t in "${targets[@]}"; do
  work=target/corpus/$t
  rm -rf "$work"
  mkdir -p "$work" "artifacts/$t"
  cp -r corpus/"$t"/. "$work"/
  echo "== fuzz $t for ${seconds}s"
  # shellcheck disable=SC2086
  if ! "${CARGO_TARGET_DIR:-target}/$host/release/$t" "$work" -max_total_time="$seconds" -timeout=1 \
      -rss_limit_mb=1024 -malloc_limit_mb=1024 -artifact_prefix="artifacts/$t/" \
      -print_final_stats=1 ${FUZZ_JOBS:+-fork=$FUZZ_JOBS} ${FUZZ_ARGS:-} 2>"target/$t.log"; then
    failed+=("$t")
    tail -n 40 "target/$t.log"
  else
    grep -E '^#[0-9]+.*DONE|^stat::(number_of_executed_units|average_exec_per_sec|peak_rss_mb)|INFO: Loaded' \
      "target/$t.log" || true
  fi
done
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzzing failed: ${failed[*]} (inputs in fuzz/artifacts/)" >&2
  exit 1
fi
echo "fuzzing: ${#targets[@]} target(s) ran ${seconds}s each with no crash, hang or out-of-memory input"
