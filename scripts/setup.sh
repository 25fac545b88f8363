#!/usr/bin/env bash
# Creates .venv at the repository root with Python 3.12 and installs eebench with its test, docs, LIBERO, Ray and serve extras.
# Usage: bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for cand in python3.12 "$(command -v pyenv >/dev/null && pyenv root)/versions/3.12"*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    [ -n "$cand" ] || continue
    if "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then
      echo "$cand"; return 0
    fi
  done
  return 1
}

PY=$(find_python) || { echo "eebench setup: Python 3.12 not found; install it (e.g. 'pyenv install 3.12') and rerun" >&2; exit 1; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[test,docs,libero,ray,serve]"
# Headless Chromium renders `eebench report`'s page in tests/test_report.py: Debian's package (no
# browser download is possible here, so Playwright's own browsers are not an option).
if ! command -v chromium >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq chromium >/dev/null
  else
    echo "eebench setup: install Chromium (tests/test_report.py renders the report page in it)" >&2
  fi
fi
echo "eebench installed: $(.venv/bin/eebench --version)"
