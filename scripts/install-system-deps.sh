#!/usr/bin/env bash
# System packages instrack needs on Debian: libusb (import open3d), EGL/Mesa (pyrender headless),
# Embree 3 and g++ (the compiled embree-packets ray caster), Chromium and its WebDriver (the
# tests drive the site of `instrack browse` in a headless browser; nothing else needs them).
# Installs only what is missing; needs root (or sudo) the first time.
set -euo pipefail
pkgs=(libusb-1.0-0 libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libgles2 libembree-dev g++
      chromium chromium-driver)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null; then
  echo "install these system packages by hand: ${missing[*]}" >&2; exit 1
fi
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
echo "installing system packages: ${missing[*]}" >&2
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
