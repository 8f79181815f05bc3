#!/usr/bin/env bash
# Matcher forward pass, openglue-rs vs the OpenGlue PyTorch code, side by side on this machine.
#
#   OPENGLUE_SRC=$OPENGLUE_SRC scripts/bench_compare.sh [PYTHON]
#
# Runs the Rust benchmark (benches/matcher.rs) and scripts/bench_pytorch.py (2 threads each),
# alternating configurations so that both see the same machine load, then prints the ratios and
# each one's share of this machine's numpy sgemm rate.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-${REFENV:?pass PYTHON or set REFENV to the reference venv}/bin/python}
src=()
[ -n "${OPENGLUE_SRC:-}" ] && src=(--openglue-src "$OPENGLUE_SRC")
out=$(mktemp)
cargo bench --bench matcher --no-run >/dev/null 2>&1
"$PY" scripts/bench_pytorch.py "${src[@]}" --only 128:512 --no-sgemm >/dev/null 2>&1 || true  # warm caches
for cfg in 128:512 128:1024 128:2048 256:1024 256:2048; do
  d=${cfg%:*}; n=${cfg#*:}
  OPENGLUE_BENCH_ONLY=$d,$n RAYON_NUM_THREADS=2 cargo bench --bench matcher 2>/dev/null | grep '^{' >> "$out"
  "$PY" scripts/bench_pytorch.py "${src[@]}" --only "$cfg" --no-sgemm 2>/dev/null | grep '^{' >> "$out"
done
"$PY" scripts/bench_pytorch.py --only 128:512 2>/dev/null | grep 'sgemm' >> "$out" || true
"$PY" - "$out" <<'PYEOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
sgemm = next((r["gflops_rate"] for r in rows if r.get("impl") == "numpy-sgemm"), None)
rust = {(r["D"], r["N"]): r for r in rows if r.get("impl") == "openglue-rs"}
torch = {(r["D"], r["N"]): r for r in rows if str(r.get("impl", "")).startswith("pytorch")}
print(f"numpy sgemm (2 threads): {sgemm} GFLOP/s")
print(f"{'D':>4} {'N':>5} {'rust s':>8} {'torch s':>8} {'speedup':>8} {'rust GF/s':>9} {'%sgemm':>7} {'torch %sgemm':>12} {'rust RSS MB':>16} {'torch RSS MB':>16}")
print(f"{'':>75} {'(peak, +compute)':>16} {'(peak, +compute)':>16}")
for key in sorted(rust):
    r, t = rust[key], torch.get(key)
    if t is None:
        continue
    share = lambda x: f"{100 * x / sgemm:.0f}%" if sgemm else "?"
    print(f"{key[0]:>4} {key[1]:>5} {r['seconds']:>8.3f} {t['seconds']:>8.3f} {t['seconds'] / r['seconds']:>7.2f}x "
          f"{r['gflops_rate']:>9.1f} {share(r['gflops_rate']):>7} {share(t['gflops_rate']):>12} "
          f"{r['peak_rss_mb']:>9.0f} +{r['peak_rss_mb'] - r['rss_after_setup_mb']:<6.0f} "
          f"{t['peak_rss_mb']:>9.0f} +{t.get('peak_rss_delta_mb', float('nan')):<6.0f}")
PYEOF
rm -f "$out"
