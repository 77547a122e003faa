#!/usr/bin/env bash
# Create .venv and install coopload with every extra (idempotent). pip builds the
# compiled allocator (coopload/core/_fastpath.c) and the simulation's control law
# (coopload/sim/_controller.c) during the install (setup.py).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
# Debian packages some tests and the docs need, installed with apt-get when missing and this runs as
# root. One attempt per virtual environment (the stamp below), whatever its outcome: a start never
# reruns apt-get (remove the stamp to try again).
apt_stamp=.venv/.coopload-apt-tried
apt_missing=()
# Offscreen MuJoCo rendering needs EGL/OSMesa from Debian when they are missing.
if ! ldconfig -p 2>/dev/null | grep -q libEGL.so.1 || ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  apt_missing+=("libegl1 libgl1 libgles2 libosmesa6 libgl1-mesa-dri")
fi
# The compare page's browser tests (tests/test_page.py) drive Debian's headless Chromium through
# Playwright; Playwright's own browser download is never used.
if ! command -v chromium >/dev/null && [ -z "${COOPLOAD_CHROMIUM:-}" ]; then
  apt_missing+=("chromium")
fi
# The docs' shell examples (curl against the service, jq to build a body) are run by tests/test_docs.py.
if ! command -v curl >/dev/null || ! command -v jq >/dev/null; then
  apt_missing+=("curl jq")
fi
# The registry's PostgreSQL tests start a throwaway cluster of Debian's server (benchmarks/postgres.py).
if ! compgen -G "/usr/lib/postgresql/*/bin/pg_ctl" >/dev/null && ! command -v pg_ctl >/dev/null; then
  apt_missing+=("postgresql")
fi
if [ ${#apt_missing[@]} -gt 0 ]; then
  if [ -e "$apt_stamp" ]; then
    echo "note: missing Debian packages (${apt_missing[*]}); apt-get was tried once already (rm $apt_stamp to retry)" >&2
  elif command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    touch "$apt_stamp"
    apt-get update -qq || echo "warning: apt-get update failed" >&2
    for group in "${apt_missing[@]}"; do  # one group at a time: one unavailable package blocks no other
      # shellcheck disable=SC2086 # the group's names, split
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $group >/dev/null \
        || echo "warning: could not install $group: the tests that need it will skip or fail" >&2
    done
  fi
fi
# Reinstall when the metadata or the C source changed since the last install, or
# when the built extension went missing while a compiler is there to build it.
stamp=.venv/.coopload-installed
needs_install() {
  [ -f "$stamp" ] || return 0
  local f
  for f in pyproject.toml setup.py src/coopload/core/_fastpath.c src/coopload/sim/_controller.c; do
    [ "$f" -nt "$stamp" ] && return 0
  done
  if command -v "${CC:-cc}" >/dev/null; then
    compgen -G "src/coopload/core/_fastpath*.so" >/dev/null || return 0
    compgen -G "src/coopload/sim/_controller*.so" >/dev/null || return 0
  fi
  return 1
}
if needs_install; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[api,sim,bench,test,sweep,docs,postgres,record]"
  touch "$stamp"
  # pip hides the build's output when the install succeeds: say here which path the allocator runs.
  state=$(env -u COOPLOAD_NO_KERNEL .venv/bin/python -c "import logging; logging.disable(); from coopload.core.native import kernel_state; print(kernel_state())") \
    || state="unknown: coopload.core does not import"
  if [ "$state" != compiled ]; then
    cat >&2 <<EOF
******************************************************************************
coopload: the compiled allocator is NOT active ($state).
coopload: the numpy path will run, about 10x slower. Install a C compiler and the
coopload: Python headers (Debian: build-essential python3-dev), then rerun this script
coopload: (see the build's reason with: .venv/bin/pip install -v -e . --no-deps).
******************************************************************************
EOF
  fi
fi
