#!/usr/bin/env bash
# Set up harvestcli on a fresh machine of this project's kind (Debian, Python 3.11, root): system packages,
# then the package itself with its test extras. Safe to run again; quiet when everything is in place.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}

# System libraries: libusb/libgl for open3d wheels (imported only by the 3D commands).
need_apt=()
for pkg in libusb-1.0-0 libgomp1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ] && command -v apt-get >/dev/null 2>&1; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}") >/dev/null \
    || echo "setup: could not install ${need_apt[*]} (continuing)" >&2
fi

# torch is pinned to 2.13.0 in pyproject.toml: the CPU build on this machine's disk satisfies it.
if ! "$PY" -c "import harvestcli, torch, cv2, rosbags, mcap, pycocotools" >/dev/null 2>&1 \
   || ! "$PY" -m pip show harvestcli >/dev/null 2>&1; then
  "$PY" -m pip install -q -e '.[dev]'
else
  # already installed: refresh the editable install's metadata only (fast, no network)
  "$PY" -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || "$PY" -m pip install -q -e '.[dev]'
fi
