#!/usr/bin/env bash
# The LeRobot environment (docs/LEROBOT.md): Python 3.12, LeRobot 0.6 (it pins torch < 2.12, numpy < 2.3,
# transformers < 5.6), this project installed under those pins (with its own simulator package and MuJoCo pin;
# never lerobot[libero], whose hf-libero overwrites the same `libero` module), then the plugin.
# Usage: integrations/lerobot/install.sh VENV
set -euo pipefail
venv=${1:?usage: integrations/lerobot/install.sh VENV}
repo=$(cd "$(dirname "$0")/../.." && pwd)
python=${LEROBOT_PYTHON:-python3.12}
if ! "$python" --version >/dev/null 2>&1 && command -v pyenv >/dev/null; then  # pyenv's 3.12, if not global
  python="$(pyenv root)/versions/$(pyenv versions --bare | grep -E '^3\.12(\.|$)' | tail -1)/bin/python3.12"
fi
"$python" -m venv --clear "$venv"
pip=("$venv/bin/python" -m pip)
"${pip[@]}" install "lerobot[dataset,transformers-dep]>=0.6,<0.7" -e "$repo" -e "$repo/integrations/lerobot" \
  "pytest>=8" pytest-timeout
# robosuite and LIBERO pull opencv-python beside LeRobot's opencv-python-headless; both install into cv2/, so
# keep exactly one (headless, within LeRobot's range) to know which cv2 runs.
"${pip[@]}" uninstall -y opencv-python opencv-python-headless
"${pip[@]}" install --no-deps "opencv-python-headless>=4.9,<4.14"
