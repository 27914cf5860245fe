#!/usr/bin/env bash
# The whole test suite, as `make test` (README, "Set-up") and CI run it; arguments go to pytest.
# Installs the browser the browser tests need when it is missing (Debian's chromium), and
# Node.js for the jsPsych plugin's build and unit tests and for axe-core.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing chromium and chromium-driver for the browser tests"
    apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null
  fi
fi
if ! command -v npm >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing nodejs and npm for the jsPsych plugin"
    apt-get update -qq && apt-get install -y -qq nodejs npm >/dev/null
  fi
fi
# The jsPsych plugin (clients/jspsych): the whole suite runs its unit tests (node's test
# runner; `npm test` also builds dist/, which the browser tests load); a run of some tests
# only builds it when the build is missing.
if [ "$#" -eq 0 ] || [ ! -f clients/jspsych/dist/index.browser.js ]; then
  (
    cd clients/jspsych
    npm ci --no-audit --no-fund --loglevel=error
    if [ "$#" -eq 0 ]; then npm test; else npm run build; fi
  )
fi
# axe-core, which the browser tests run on every page they look at (tests/browser/axe).
if [ ! -f tests/browser/axe/node_modules/axe-core/axe.min.js ]; then
  (cd tests/browser/axe && npm ci --no-audit --no-fund --loglevel=error)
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
