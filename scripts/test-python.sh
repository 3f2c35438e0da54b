#!/usr/bin/env bash
# The Python half of the test command (README, .ci/run), after `cargo test --release
# --workspace` (which builds the CLI the suite compares against): the package built from
# ./python into a fresh virtual environment, then its pytest suite.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/pytest-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --disable-pip-version-check ./python pytest numpy
# From outside the source tree, so `import edmpose` is the installed package.
(cd target && "pytest-venv/bin/python" -m pytest -q ../python/tests)
