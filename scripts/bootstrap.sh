#!/usr/bin/env bash
# Create .venv and install the locked dependencies plus tacpat itself.
# Also makes sure the system libraries the wheels need are present:
#   libusb-1.0-0  (Open3D's wheel links against it and fails to import without it)
#   g++ and libgomp (probreg ships only an sdist that compiles C++ with OpenMP)
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=.venv

need_debs=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need_debs+=(libusb-1.0-0)
command -v g++ >/dev/null 2>&1 || need_debs+=(g++)
if [ ${#need_debs[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing system packages: ${need_debs[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_debs[@]}" >/dev/null
  else
    echo "bootstrap: missing system packages: ${need_debs[*]}" >&2
    echo "bootstrap: run:  sudo apt-get install -y ${need_debs[*]}   then run make again" >&2
    exit 1
  fi
fi

if ! "$PYTHON" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
  echo "bootstrap: tacpat needs Python >= 3.11; $PYTHON is $("$PYTHON" --version 2>&1)." >&2
  echo "bootstrap: run with PYTHON=/path/to/python3.11 make ..." >&2
  exit 1
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "bootstrap: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
if [ ! -x "$VENV/bin/uv" ]; then
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check uv
fi
echo "bootstrap: installing locked dependencies (first run takes a few minutes: probreg compiles)"
"$VENV/bin/uv" pip install -q --python "$VENV/bin/python" -r requirements.lock
"$VENV/bin/uv" pip install -q --python "$VENV/bin/python" --no-deps -e .
"$VENV/bin/python" -c 'import open3d, probreg, trimesh, manifold3d, cv2, taxim' \
  || { echo "bootstrap: the environment installed but an import failed (see above)" >&2; exit 1; }
touch "$VENV/.installed"
echo "bootstrap: ready ($VENV)"
