#!/usr/bin/env bash
# Idempotent set-up for cstwm-torchrl (called by `make setup`).
#
# 1. a virtual environment in the repository (.venv, or $VENV);
# 2. PyTorch: the CPU build pinned below on machines without an NVIDIA driver (an
#    unpinned torch pulls a multi-GB CUDA build); GPU users keep the torch they bring;
# 3. `pip install -e .[dev,ray]` (Ray: collection and evaluation on a cluster, and their tests);
# 4. a Vulkan device for SAPIEN: if SAPIEN cannot find a rendering device and this is
#    Debian bookworm, install Mesa's lavapipe from bookworm-backports (Mesa >= 24.3 has
#    VK_KHR_external_semaphore_fd, which SAPIEN needs). Nothing is done when SAPIEN
#    already finds a device (e.g. an NVIDIA machine).
# Each step is skipped when its result is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
TORCH_CPU_PIN="torch==2.13.0"
STAMP="$VENV/.cstwm-setup"

log() { printf '[setup] %s\n' "$*"; }

if [ ! -x "$VENV/bin/python" ]; then
  log "creating virtual environment $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
PIP=("$VENV/bin/python" -m pip)

if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    log "NVIDIA driver found: installing the default (CUDA) torch"
    "${PIP[@]}" install -q torch
  else
    log "no NVIDIA driver: installing the CPU build $TORCH_CPU_PIN"
    "${PIP[@]}" install -q "$TORCH_CPU_PIN"
  fi
fi

# Reinstall the project only when its metadata changed since the last set-up.
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ]; then
  log "pip install -e .[dev,ray]"
  "${PIP[@]}" install -q -e ".[dev,ray]"
  touch "$STAMP"
fi

probe_render() {
  "$VENV/bin/python" - <<'PYEOF' 2>/dev/null
import warnings
warnings.filterwarnings("ignore")
import sapien
sapien.Scene()
PYEOF
}

if probe_render; then
  log "SAPIEN finds a rendering device"
else
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" != "bookworm" ]; then
    log "SAPIEN cannot find a Vulkan rendering device and this is not Debian bookworm:"
    log "install a Vulkan driver with VK_KHR_external_semaphore_fd (Mesa >= 24.3 lavapipe, or a GPU driver)"
    exit 1
  fi
  log "SAPIEN cannot find a rendering device: installing mesa-vulkan-drivers from bookworm-backports"
  src=/etc/apt/sources.list.d/cstwm-bookworm-backports.sources
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    # Use the same mirror as the machine's own bookworm source.
    mirror=$(grep -rhs -A3 '^URIs:' /etc/apt/sources.list.d/*.sources | awk '/^URIs:/{print $2}' | grep -v security | head -n1)
    if [ -z "$mirror" ]; then
      mirror=$(awk '/^deb .* bookworm /{print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)
    fi
    [ -n "$mirror" ] || { log "no Debian mirror found in the apt sources"; exit 1; }
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$mirror" > "$src"
  fi
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  probe_render || { log "SAPIEN still finds no rendering device after installing Mesa"; exit 1; }
  log "SAPIEN renders with $(dpkg-query -W -f='mesa-vulkan-drivers ${Version}' mesa-vulkan-drivers)"
fi
