#!/usr/bin/env bash
# Set up (venv + packages) and run the main job: start the HTTP service (prints the URLs of the compare page and /docs).
# Options go to `coopload serve` (--host, --port, --workers); defaults: 127.0.0.1:8000, 1 worker.
# Set COOPLOAD_TOKEN to require `Authorization: Bearer <token>` on /v1. Stop with Ctrl-C.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/coopload serve --host "${COOPLOAD_HOST:-127.0.0.1}" --port "${COOPLOAD_PORT:-8000}" "$@"
