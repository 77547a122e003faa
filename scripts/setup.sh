#!/usr/bin/env bash
# Create .venv and install coopload with its test extras (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# Offscreen MuJoCo rendering needs EGL/OSMesa from Debian when they are missing.
if ! ldconfig -p 2>/dev/null | grep -q libEGL.so.1 || ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      libegl1 libgl1 libgles2 libosmesa6 libgl1-mesa-dri >/dev/null) || echo "warning: could not install EGL/OSMesa" >&2
  fi
fi
stamp=.venv/.coopload-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  touch "$stamp"
fi
