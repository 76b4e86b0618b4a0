#!/usr/bin/env bash
# Installs the system packages picar-slam needs, where this user can (root or passwordless sudo);
# otherwise says the exact command to run. Usage: scripts/system-deps.sh [--browser]
#   libzbar0           the zbar library behind pyzbar (the optional second QR decoder)
#   chromium(-driver)  headless browser for the dashboard's browser test (--browser only)
set -u
pkgs=(libzbar0)
if [ "${1:-}" = "--browser" ]; then
  pkgs+=(chromium chromium-driver)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
  echo "system-deps: no apt-get here; install these yourself: ${missing[*]}" >&2
  exit 0
fi
if [ "$(id -u)" -eq 0 ]; then
  sudo=""
elif sudo -n true 2>/dev/null; then
  sudo="sudo"
else
  echo "system-deps: missing ${missing[*]}. Run: sudo apt-get update && sudo apt-get install -y ${missing[*]}" >&2
  exit 0
fi
echo "system-deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q "${missing[@]}" >/dev/null
