#!/usr/bin/env bash
# Makes (once) and prints the Python of a virtual environment with what a
# requirements file lists, for the tests that check rlcnn against outside
# tools (tests/onnx_interop.rs: ONNX Runtime and numpy from PyPI).
#
#   tools/python-env.sh [REQUIREMENTS]   (default tools/requirements-onnx.txt)
#
# The environment lives in ${RLCNN_PYTHON_ENV_DIR:-$HOME/.cache/rlcnn}/<name>-<hash>,
# the hash of the requirements file, so it is made once per machine and per
# requirements and reused by every later run (CI's fresh clones included).
# The last line printed on standard output is the environment's python.
# Needs python3 with the venv module and access to PyPI the first time.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
req="${1:-$here/requirements-onnx.txt}"
python="${PYTHON:-python3}"
if ! command -v "$python" >/dev/null 2>&1; then
  echo "python3 is needed to make the environment (Debian: apt-get install python3 python3-venv)" >&2
  exit 1
fi
hash="$(sha256sum "$req" | cut -c1-12)"
root="${RLCNN_PYTHON_ENV_DIR:-${HOME:-/tmp}/.cache/rlcnn}"
env_dir="$root/$(basename "$req" .txt)-$hash"
if [ ! -x "$env_dir/bin/python" ] || [ ! -f "$env_dir/.complete" ]; then
  mkdir -p "$root"
  rm -rf "$env_dir"
  echo "making $env_dir (once) from $req" >&2
  if ! "$python" -m venv "$env_dir" >&2; then
    echo "python3 -m venv failed (Debian: apt-get install python3-venv)" >&2
    exit 1
  fi
  "$env_dir/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
  touch "$env_dir/.complete"
fi
echo "$env_dir/bin/python"
