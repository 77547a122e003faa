#!/usr/bin/env bash
# Set up (venv + packages) and run the main job: allocate the paper's worked example.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/coopload allocate examples/paper.json
