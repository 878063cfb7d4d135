#!/usr/bin/env bash
# System libraries for headless MuJoCo rendering (the MetaWorld benchmark in enfold.envs): EGL with Mesa's software
# device first, OSMesa as the fallback (see src/enfold/envs/rendering.py). Idempotent: installs only what is missing,
# and only as root with apt-get; otherwise it says what to install and exits 0 so `make` can go on.
set -euo pipefail

PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)

if ! command -v dpkg-query >/dev/null 2>&1; then
    echo "install_system_deps: not a Debian/Ubuntu system; install EGL (Mesa) or OSMesa yourself" \
        "(the libraries ${PACKAGES[*]} provide), or set MUJOCO_GL to a working backend." >&2
    exit 0
fi

missing=()
for package in "${PACKAGES[@]}"; do
    # "install ok installed" is the only status that means the package is really there (not just configured away).
    if [[ "$(dpkg-query -W -f='${Status}' "$package" 2>/dev/null)" != "install ok installed" ]]; then
        missing+=("$package")
    fi
done

if [[ ${#missing[@]} -eq 0 ]]; then
    echo "install_system_deps: all present (${PACKAGES[*]})"
    exit 0
fi

if [[ "$(id -u)" -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install_system_deps: missing Debian packages: ${missing[*]}" >&2
    echo "install_system_deps: run as root: apt-get update && apt-get install -y --no-install-recommends ${missing[*]}" >&2
    echo "install_system_deps: without them the MetaWorld environment cannot render (its tests fail with this hint)." >&2
    exit 0
fi

echo "install_system_deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
# A fresh container has empty package lists; refresh them once, only when something has to be installed.
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}"
