#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian 12 machine (run as root, or with sudo available):
# Debian packages that are missing, then .venv with the project installed editable.
# Python packages at the versions of constraints.txt. A second run only checks (dpkg query + a
# stamp on pyproject.toml and constraints.txt) and returns quickly.
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES=(
  ffmpeg                    # ffprobe: the independent reader of our TS files
  picocom                   # a real operator terminal for the console test
  aravis-tools              # arv-fake-gv-camera-0.8: a simulated GigE Vision camera
  gir1.2-aravis-0.8         # gi.repository.Aravis
  libgirepository1.0-dev libcairo2-dev pkg-config   # to build PyGObject<3.51
  iproute2 util-linux       # ip, unshare: private network namespaces for Aravis tests
  systemd                   # systemd-analyze verify for the units
  python3-venv
)

missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.courtside-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing courtside and its dependencies into .venv"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -c constraints.txt -e '.[test]'
  echo "$want" > "$stamp"
fi
