#!/usr/bin/env bash
# Run the test suite (core tests, Blender tests, packaging tests) in the project's .venv.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
python -m pytest -q "$@"
