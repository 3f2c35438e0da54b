#!/usr/bin/env bash
# The test command (README, .ci/run): the Rust workspace in release mode (unit, integration
# and doc tests), then the Python package built from ./python into a fresh virtual
# environment and its pytest suite.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --workspace
venv=target/pytest-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check ./python pytest numpy
# From outside the source tree, so `import edmpose` is the installed package.
(cd target && "pytest-venv/bin/python" -m pytest -q ../python/tests)
