#!/usr/bin/env bash
# Run stable-baselines3's own tests that exercise SAC, with MBPO bound in place of SAC.
#
#   tests/sb3_suite/run.sh            # MBPO in place of SAC, checked against SAC's baseline
#   tests/sb3_suite/run.sh SAC        # the baseline: which of these tests SAC itself passes
#
# SB3's tests are not part of this repository: the sdist of the installed SB3 version is
# downloaded from the package index (cached in $SB3_SUITE_CACHE, default ~/.cache/sb3_mbrl_suite).
# Extra arguments go to pytest (e.g. -k test_her). Exit status: 0 when every test SAC passes
# also passes with MBPO, except the documented refusals, which must fail with MBPO's message.
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/../.." && pwd)"
ALGO="${1:-MBPO}"
[ $# -gt 0 ] && shift
VERSION="$(python -c 'import stable_baselines3; print(stable_baselines3.__version__)')"
CACHE="${SB3_SUITE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/sb3_mbrl_suite}"
SRC="$CACHE/stable_baselines3-$VERSION"
if [ ! -d "$SRC/tests" ]; then
  mkdir -p "$CACHE"
  python -m pip download --quiet --no-binary :all: --no-deps "stable-baselines3==$VERSION" -d "$CACHE"
  tar -xzf "$CACHE/stable_baselines3-$VERSION.tar.gz" -C "$CACHE"
fi
# the test modules that name SAC; the plugin keeps the tests in them that exercise it
FILES=$(cd "$SRC" && grep -l "SAC" tests/test_*.py)
REPORT="${SB3_SUITE_REPORT:-$CACHE/report-$ALGO-$VERSION.xml}"
START=$(date +%s)
set +e
(cd "$SRC" && PYTHONPATH="$ROOT:$HERE${PYTHONPATH:+:$PYTHONPATH}" SB3_SUITE_ALGO="$ALGO" \
  python -m pytest -p sb3_suite_plugin -p no:cacheprovider -q --rootdir "$SRC" \
  --junitxml "$REPORT" $FILES "$@" > "$CACHE/pytest-$ALGO.log" 2>&1)
set -e
echo "SB3 $VERSION suite, $ALGO in place of SAC: $(( $(date +%s) - START )) s wall"
python "$HERE/check.py" "$REPORT" --algo "$ALGO" --version "$VERSION" \
  --baseline "$HERE/sac_baseline-$VERSION.txt" --refusals "$HERE/refusals.txt"
