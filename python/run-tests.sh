#!/usr/bin/env bash
# Builds the Python module into a virtual environment cached under
# ~/.cache/rlcnn/ (maturin, numpy and pytest from PyPI, once) and runs its
# pytest tests. `.ci/test` runs it after the Rust tests, whose CLI binary
# (target/debug/rlcnn) the tests compare against. The module is built with
# `maturin develop` in the dev profile, which reuses the dependencies the
# Rust tests compiled (optimized), and with rlcnn and the module optimized
# too (opt-level 2, like the Rust tests): unoptimized, the tests' inference
# took 140 s against 7 s, for 15 s more compiling. `pip install ./python`
# (the book's Python chapter) builds a release wheel.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${RLCNN_PYTHON_VENV:-$HOME/.cache/rlcnn/python-bindings-venv}"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import numpy, pytest, maturin" 2>/dev/null; then
  echo "making the Python bindings' virtual environment in $venv (maturin, numpy, pytest from PyPI)"
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "maturin>=1.5,<2" "numpy>=1.21" "pytest>=7"
fi
CARGO_PROFILE_DEV_OPT_LEVEL=2 VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" "$venv/bin/maturin" develop -q \
  --manifest-path python/Cargo.toml
"$venv/bin/python" -m pytest -q python/tests "$@"
