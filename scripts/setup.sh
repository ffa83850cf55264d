#!/usr/bin/env bash
# Idempotent environment setup: Debian packages for headless MuJoCo (EGL) and the console's
# browser tests (chromium, which Playwright drives: it downloads no browser), then the venv.
# Fast when everything is already there: apt is skipped when the packages are installed, pip
# when pyproject.toml has not changed since the last install.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 chromium procps)  # procps: pkill, which make demo uses
missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $PYTHON"
  "$PYTHON" -m venv .venv
fi

stamp=.venv/.phoenix-installed
# The editable install maps the top-level packages found when it ran: a new package
# (e.g. orchestrator/) needs a reinstall as much as a changed pyproject.toml does.
want=$( (cat pyproject.toml; ls -d */__init__.py) | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Python packages (torch CPU build from the local wheel cache)"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first, pinned, so nothing pulls a CUDA build in through a looser requirement.
  .venv/bin/python -m pip install -q "torch==2.13.0"
  .venv/bin/python -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi
