#!/usr/bin/env bash
# The browser the viewer's browser test drives: Debian's chromium (Playwright is told its
# path, so no browser is downloaded). Installs it when missing and apt is usable as root;
# otherwise says why and carries on, and the browser test skips with that reason.
set -u
if command -v chromium >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install-test-browser: chromium not found and cannot be installed here (needs root and apt-get);" \
         "the viewer browser test will skip. Install Debian's 'chromium' package to run it." >&2
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
if ! apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1; then
    apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 \
        || echo "install-test-browser: apt-get could not install chromium; the viewer browser test will skip." >&2
fi
exit 0
