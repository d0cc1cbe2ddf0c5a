#!/usr/bin/env bash
# The main demo: fusion -> completion -> texture super-resolution on generated data (see README).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
python tools/demo.py "$@"
