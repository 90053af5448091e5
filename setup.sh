#!/usr/bin/env bash
# Creates .venv (Python 3.12) and installs the project with its dev and export extras. Safe to rerun.
#   ./setup.sh            # uses $PYTHON, else python3.12 on PATH, else a pyenv 3.12
set -euo pipefail
cd "$(dirname "$0")"

find_python() {
  if [ -n "${PYTHON:-}" ]; then echo "$PYTHON"; return; fi
  if python3.12 --version >/dev/null 2>&1; then command -v python3.12; return; fi
  for candidate in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12; do
    if [ -x "$candidate" ]; then echo "$candidate"; return; fi
  done
  echo "setup.sh: Python 3.12 not found (LeRobot 0.7 needs >= 3.12). Install it or set PYTHON=/path/to/python3.12." >&2
  exit 1
}

# FFmpeg's shared libraries let torchcodec load; without them LeRobot prints a long traceback on every
# import before it falls back to PyAV. Debian 12 names; skipped where apt or root is missing.
if ! ldconfig -p 2>/dev/null | grep -q libavcodec; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "setup.sh: installing FFmpeg shared libraries (apt) for torchcodec"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8 >/dev/null \
      || echo "setup.sh: could not install FFmpeg libraries; video decoding falls back to PyAV" >&2
  else
    echo "setup.sh: FFmpeg shared libraries missing; install them (e.g. apt-get install libavcodec59 ...) to silence torchcodec" >&2
  fi
fi

# EGL (Mesa) renders MuJoCo headless (MUJOCO_GL=egl) for the Meta-World benchmark.
if ! ldconfig -p 2>/dev/null | grep -q libEGL.so.1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "setup.sh: installing EGL/Mesa (apt) for headless MuJoCo rendering"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 >/dev/null \
      || echo "setup.sh: could not install EGL; Meta-World rendering will fail" >&2
  else
    echo "setup.sh: libEGL missing; install libegl1 libegl-mesa0 for headless Meta-World rendering" >&2
  fi
fi

# Chromium (Debian's package) opens the main job's report.html in the page test (tests/test_experiment.py,
# through playwright of the dev extra; never `playwright install`); the test skips without it.
if [ ! -x /usr/bin/chromium ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "setup.sh: installing Chromium (apt) for the report page's browser test"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null \
      || echo "setup.sh: could not install Chromium; the report page's browser test will skip" >&2
  else
    echo "setup.sh: /usr/bin/chromium missing; install it (apt-get install chromium) for the report page's browser test" >&2
  fi
fi

PY=$(find_python)
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[dev,export]'
# The LeRobot env plugin (--env.type=retovla_metaworld|retovla_libero|retovla_toy): a distribution of its own,
# since LeRobot imports plugins by distribution name; its code is the toolkit's, installed by the line above.
.venv/bin/python -m pip install -q --no-deps -e ./packages/lerobot_env_retovla
HF_HUB_OFFLINE=1 .venv/bin/retovla tiny-vlm >/dev/null
# LIBERO offline: link hf-libero's assets folder to the bundled meshes, then check nothing else is missing
HF_HUB_OFFLINE=1 .venv/bin/retovla libero check --fix
echo "setup.sh: ready (.venv, $(.venv/bin/python --version))"
