#!/usr/bin/env bash
# The CadQuery plugin in its own environment: CadQuery 2.8 (OCP 7.9) and NO build123d.
# CadQuery and build123d pin different OCP builds that install into the same package, so they
# cannot share .venv. This creates .venv-cq (Python 3.11), installs CadQuery, the project
# without its dependencies (so no 'cad' extra, no build123d), then the project's base
# dependencies and pytest, and runs tests/test_cadquery_plugin.py there.
#   usage: bash .ci/cadquery.sh        (VENV_CQ and PYTHON311 override the defaults)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV_CQ:-.venv-cq}"
PY="${PYTHON311:-python3.11}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check)
"${PIP[@]}" "cadquery>=2.8,<2.9"
"${PIP[@]}" --no-deps -e .
# Base dependencies only (prebent_cad/__init__ imports them); extras stay out.
mapfile -t DEPS < <("$VENV/bin/python" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]))')
"${PIP[@]}" "${DEPS[@]}" "pytest>=8,<10"

if "$VENV/bin/python" -c 'import build123d' 2>/dev/null; then
  echo "cadquery.sh: build123d is installed in $VENV; the plugin must be tested without it" >&2
  exit 1
fi
"$VENV/bin/python" -c 'import cadquery, OCP; print("cadquery", cadquery.__version__, "OCP", OCP.__version__)'
# PREBENT_REQUIRE_CADQUERY turns the test module's skip (no CadQuery) into a failure here.
PREBENT_REQUIRE_CADQUERY=1 "$VENV/bin/python" -m pytest tests/test_cadquery_plugin.py -q -p no:cacheprovider
