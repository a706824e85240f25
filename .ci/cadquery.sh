#!/usr/bin/env bash
# The CadQuery plugin's environment: CadQuery 2.8 (OCP 7.9) and NO build123d.
# CadQuery and build123d pin different OCP builds that install into the same package, so they
# cannot share an environment. This creates .venv-cq (Python 3.11), installs CadQuery, the
# project without its dependencies (editable, from this checkout), then the project's base
# dependencies except build123d (which would bring its own OCP), and runs
# tests/test_cadquery_plugin.py there.
#   usage: bash .ci/cadquery.sh             build (or update) .venv-cq and run the plugin's tests
#          bash .ci/cadquery.sh --no-test   only build it (`make cadquery-env`)
#   VENV_CQ and PYTHON311 override the defaults (.venv-cq, python3.11).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV_CQ:-.venv-cq}"
PY="${PYTHON311:-python3.11}"
RUN_TESTS=1
case "${1:-}" in
  "") ;;
  --no-test) RUN_TESTS=0 ;;
  *) echo "usage: bash .ci/cadquery.sh [--no-test]" >&2; exit 2 ;;
esac

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check)
"${PIP[@]}" "cadquery>=2.8,<2.9"
"${PIP[@]}" --no-deps -e .
# Base dependencies (prebent_cad/__init__ imports them), build123d excluded on purpose; no extras.
mapfile -t DEPS < <("$VENV/bin/python" - <<'PYEOF'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
print("\n".join(d for d in deps if re.match(r"[A-Za-z0-9._-]+", d).group(0).lower() != "build123d"))
PYEOF
)
"${PIP[@]}" "${DEPS[@]}" "pytest>=8,<10"

if "$VENV/bin/python" -c 'import build123d' 2>/dev/null; then
  echo "cadquery.sh: build123d is installed in $VENV; the plugin must be tested without it" >&2
  exit 1
fi
"$VENV/bin/python" -c 'import cadquery, OCP; print("cadquery", cadquery.__version__, "OCP", OCP.__version__)'
if [ "$RUN_TESTS" = 1 ]; then
  # PREBENT_REQUIRE_CADQUERY turns the test module's skip (no CadQuery) into a failure here.
  PREBENT_REQUIRE_CADQUERY=1 "$VENV/bin/python" -m pytest tests/test_cadquery_plugin.py -q -p no:cacheprovider
else
  echo "cadquery.sh: $VENV is ready; in it, 'import prebent_cad.cad.cadquery' adds cadquery.Workplane.prebentRod"
fi
