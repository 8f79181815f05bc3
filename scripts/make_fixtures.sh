#!/usr/bin/env bash
# Regenerates every committed fixture with one command (never run by CI; CI has no Python).
#
#   scripts/make_fixtures.sh [PYTHON]
#
# PYTHON defaults to $REFENV/bin/python, a venv made from scripts/requirements.txt:
#   python3 -m venv $REFENV && $REFENV/bin/pip install -r scripts/requirements.txt
# Set OPENGLUE_SRC to an extracted ucuapps/OpenGlue checkout to cross-check the PyTorch reference
# against the upstream modules while the fixtures are written (recommended).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-${REFENV:?pass PYTHON or set REFENV to the reference venv}/bin/python}
cross=()
if [ -n "${OPENGLUE_SRC:-}" ]; then
  cross=(--openglue-src "$OPENGLUE_SRC")
fi
"$PY" scripts/make_torch_io_fixtures.py
"$PY" scripts/make_torch_legacy_fixtures.py
"$PY" scripts/make_matcher_fixtures.py "${cross[@]}"
"$PY" scripts/make_matcher_layer_fixtures.py
"$PY" scripts/make_sift_fixtures.py
"$PY" scripts/make_sift_kornia_fixtures.py
"$PY" scripts/make_geometry_fixtures.py
"$PY" scripts/make_superpoint_fixtures.py "${cross[@]}"
"$PY" scripts/make_affnet_hardnet_fixtures.py "${cross[@]}"
"$PY" scripts/make_cnn_layer_fixtures.py
du -sh fixtures
