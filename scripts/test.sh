#!/usr/bin/env bash
# The whole test suite, as `make test` (README, "Set-up") and CI run it; arguments go to pytest.
# Installs the browser the browser tests need when it is missing (Debian's chromium).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing chromium and chromium-driver for the browser tests"
    apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null
  fi
fi
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
mkdir -p test-artifacts
status=0
.venv/bin/python -m pytest -q -p no:cacheprovider "$@" || status=$?
if [ "$status" -eq 5 ]; then
  echo "no test ran: failing" >&2
  exit 1
fi
exit "$status"
