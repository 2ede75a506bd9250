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

# pyproject.toml asks only torch>=2.5 (a GPU user keeps a CUDA build); constraints.txt pins the CPU build of
# 2.13.0 on this machine's disk, and the versions of ruff and mypy that .ci/run calls. When everything is already
# installed this only checks the requirements and refreshes the editable install (seconds). The cluster extra (ray,
# for --engine ray) is installed too, so CI runs the Ray tests.
log=$(mktemp)
if ! "$PY" -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[dev,cluster]' >"$log" 2>&1; then
  cat "$log" >&2
  echo "setup: pip install -c constraints.txt -e '.[dev,cluster]' failed" >&2
  exit 1
fi
rm -f "$log"
