#!/usr/bin/env bash
# Installs everything the tests and the default runs need: the pinned Python packages (requirements.lock,
# without dependency resolution, so the GUI OpenCV build that LIBERO asks for never lands) and the package
# itself in editable mode, plus OSMesa for the reference LIBERO renderer (one orientation test uses it).
set -euo pipefail
cd "$(dirname "$0")"
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null) \
      || echo "install.sh: could not install libosmesa6; the reference-render test will be skipped" >&2
  else
    echo "install.sh: install libosmesa6 (OSMesa) for the reference-render test" >&2
  fi
fi
python -m pip install --disable-pip-version-check -q --no-deps -r requirements.lock
python -m pip install --disable-pip-version-check -q --no-deps -e .
# The scene cache: the 40 tasks of the four evaluation suites exported from the LIBERO assets (~2 min once;
# tasks already exported are skipped). Compact scene bundles are built on first use.
python -m mjx_tasks.assets.export
