#!/usr/bin/env bash
# Sets up defgoal_sys on a fresh Debian machine; every step is skipped when already done.
#   bash scripts/setup.sh          # runtime: Debian GL libraries, .venv, the package
#   bash scripts/setup.sh --test   # also what the test suite needs (pytest, chromium)
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0
for arg in "$@"; do
  case "$arg" in
    --test) want_test=1 ;;
    *) echo "setup.sh: unknown argument '$arg' (expected --test)" >&2; exit 2 ;;
  esac
done

log() { echo "[setup] $*" >&2; }

# 1. Debian packages: Drake's headless VTK renderer needs EGL + Mesa (it can segfault
#    without them); C and C++ compilers build the PointConv kernels (step 4); the MeshCat
#    browser test needs chromium.
apt_packages=(libegl1 libegl-mesa0 libgl1-mesa-dri gcc g++ libc6-dev)
if [ "$want_test" = 1 ]; then apt_packages+=(chromium); fi
missing=()
for pkg in "${apt_packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$pkg")
  fi
done
if [ "${#missing[@]}" -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  sudo_cmd=""
  if [ "$(id -u)" != 0 ]; then sudo_cmd="sudo"; fi
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# 2. Python 3.12 (drake 1.58 ships no wheel for 3.11).
find_python() {
  for candidate in python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 python3; do
    if command -v "$candidate" >/dev/null 2>&1 &&
       "$candidate" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; then
      command -v "$candidate"; return 0
    fi
  done
  return 1
}
if [ ! -x .venv/bin/python ]; then
  python_bin=$(find_python) || { echo "setup.sh: Python 3.12 not found (install it or pyenv 3.12.x)" >&2; exit 1; }
  log "creating .venv with $python_bin"
  "$python_bin" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi

# 3. The package and its Python dependencies (re-installed only when pyproject.toml changes).
extras=""
if [ "$want_test" = 1 ]; then extras="[test]"; fi
stamp=".venv/.defgoal_sys-installed${extras}"
digest=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$digest" ]; then
  log "installing defgoal_sys${extras} into .venv"
  .venv/bin/python -m pip install -q -e ".${extras}"
  echo "$digest" > "$stamp"
fi
# 4. The compiled PointConv kernels as torch operators, one library per fixed ISA level
#    (x86-64-v3, x86-64-v4; the loader picks the CPU's at run time and never compiles). If
#    this fails the networks keep their torch code, with a warning.
if ! .venv/bin/python -m defgoal_sys.nets.native >/dev/null; then
  log "warning: building the PointConv kernels failed; inference uses the slower torch path"
fi
log "ready: .venv/bin/python"
