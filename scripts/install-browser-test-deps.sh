#!/usr/bin/env bash
# Installs what the browser end-to-end test of `spacer serve` needs: Debian's `chromium` and
# `chromium-driver` (chromedriver). Does nothing when both are already installed.
# Used by .ci/run; safe to run by hand (needs root or sudo for apt-get).
set -euo pipefail

if command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; then
    echo "browser test deps: chromium and chromedriver already installed"
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then
        SUDO="sudo"
    else
        echo "browser test deps: need root (or sudo) to apt-get install chromium chromium-driver" >&2
        exit 1
    fi
fi

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends chromium chromium-driver
echo "browser test deps: installed $(chromium --version 2>/dev/null || echo chromium)"
