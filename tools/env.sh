#!/usr/bin/env bash
# Create (or reuse) .venv at the repository root with the pinned environment, and install HiFi 3D
# into it so that `.venv/bin/python -m hifi3d --help` works. Sourced by the other tools/ scripts.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
STAMP="$VENV/.hifi3d-requirements"
PY="${PYTHON:-python3.11}"
if ! command -v "$PY" >/dev/null 2>&1; then
  echo "HiFi 3D needs Python 3.11 (bpy 5.0.1 is built for it); set PYTHON=/path/to/python3.11" >&2
  exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  echo "== creating $VENV" >&2
  "$PY" -m venv "$VENV"
fi
if ! cmp -s "$ROOT/requirements.txt" "$STAMP" 2>/dev/null; then
  echo "== installing pinned requirements (first run takes a few minutes)" >&2
  "$VENV/bin/python" -m pip install -q -r "$ROOT/requirements.txt"
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$ROOT"
  cp "$ROOT/requirements.txt" "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
