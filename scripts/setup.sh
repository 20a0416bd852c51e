#!/usr/bin/env bash
# One-time set-up: system libraries, a virtual environment in .venv, the package in editable mode.
# Idempotent: a second run only checks that everything is there.
set -euo pipefail
cd "$(dirname "$0")/.."

# Open3D links against libusb-1.0 (and libgomp); install them when missing.
need_apt=()
ldconfig -p | grep -q libusb-1.0.so.0 || need_apt+=(libusb-1.0-0)
ldconfig -p | grep -q libgomp.so.1 || need_apt+=(libgomp1)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}") >/dev/null
  else
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.panotaichi-installed
if [ ! -f "$stamp" ] || [ setup.cfg -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e '.[dev,labels,batch]'
  touch "$stamp"
fi
