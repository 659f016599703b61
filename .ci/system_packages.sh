#!/usr/bin/env bash
# System packages the tests need beyond the virtual environment (run by `make setup`).
#   chromium — test/attack/test_report_html.py opens the HTML reports in headless Chromium (the Debian
#              package, /usr/bin/chromium, driven over the DevTools pipe; no browser download).
# Installed with apt-get when missing and this is root (CI runs as root); otherwise a warning, and
# the browser test skips (under CI=true it fails instead, so a CI machine can never skip it).
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "==> installing chromium (Debian package) for the HTML report test"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  command -v chromium >/dev/null
else
  echo "WARNING: chromium is not installed and this is not root: test/attack/test_report_html.py will skip" \
       "(install it with: sudo apt-get install chromium)" >&2
fi
