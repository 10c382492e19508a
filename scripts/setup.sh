#!/usr/bin/env bash
# Create a virtualenv with everything patchalign needs, including the Meta-World and MiniLM
# extras and the test tools.
#
#   bash scripts/setup.sh           .venv from the pinned set requirements/constraints.txt
#                                   (the versions CI last passed with), then checks that the
#                                   installed versions are exactly the pinned ones
#   bash scripts/setup.sh --latest  .venv-latest with the newest releases that pyproject.toml's
#                                   ranges allow (what a user installing the library gets today)
#   bash scripts/setup.sh --lock    rewrite requirements/constraints.txt from .venv-latest
#                                   (run after the tests passed in .venv-latest)
#
# torch/torchvision are installed FIRST at their pins: open_clip needs a torchvision that
# imports, and an unpinned torch requirement resolved before them would pull several GB of
# CUDA wheels from the registry. Upgrading the pinned set is described in docs/installing.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
LOCK=requirements/constraints.txt
EXTRAS="metaworld,minilm,dev"
TORCH_PINS=("torch==2.14.1" "torchvision==0.29.1")

mode="${1:-pinned}"
case "$mode" in
  pinned) VENV="${VENV:-.venv}" ;;
  --latest) VENV="${VENV:-.venv-latest}" ;;
  --lock)
    VENV="${VENV:-.venv-latest}"
    if [ ! -x "$VENV/bin/python" ]; then
      echo "no $VENV: run 'bash scripts/setup.sh --latest' and its tests first" >&2
      exit 1
    fi
    tmp="$(mktemp "$LOCK.XXXXXX")"
    {
      echo "# The pinned set that scripts/setup.sh (and so CI) installs. Regenerate (docs/installing.md):"
      echo "#   bash scripts/setup.sh --latest && .venv-latest/bin/python -m pytest -q && bash scripts/setup.sh --lock"
      echo "# tests/test_install_pins.py checks it against pyproject.toml's ranges."
      "$VENV/bin/python" -m pip freeze --exclude-editable | grep -v -i '^patchalign' | LC_ALL=C sort -f
    } > "$tmp"
    mv "$tmp" "$LOCK"
    echo "wrote $LOCK ($(grep -c '==' "$LOCK") pins)"
    exit 0
    ;;
  *) echo "usage: bash scripts/setup.sh [--latest | --lock]" >&2; exit 2 ;;
esac

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
pip_install() { "$VENV/bin/python" -m pip install -q "$@"; }
# Our own package builds without a warning from its build backend. pip -q hides build output, so
# a deprecation of something in pyproject.toml (setuptools dates the end of what it deprecates:
# "By 2027-Feb-18 ... your builds will no longer be supported") would pass unseen until the
# install breaks. One verbose build of our wheel alone (no dependencies: only our metadata),
# failing on any warning class of setuptools or of a build frontend, with the warning shown.
check_build_warnings() {
  local dir pattern="(Setuptools[A-Za-z]*|BuildBackend)Warning"
  dir="$(mktemp -d)"
  if ! "$VENV/bin/python" -m pip wheel --no-deps -v -w "$dir" . > "$dir/build.log" 2>&1; then
    cat "$dir/build.log" >&2
    echo "building the patchalign wheel failed" >&2
    rm -rf "$dir"; exit 1
  fi
  if grep -E -q "$pattern" "$dir/build.log"; then
    echo "building patchalign warns about its own metadata (pyproject.toml); fix it:" >&2
    grep -E -A12 "$pattern" "$dir/build.log" | sed 's/^ *//' | awk '!seen[$0]++' >&2
    rm -rf "$dir"; exit 1
  fi
  rm -rf "$dir"
  echo "patchalign's metadata builds without warnings"
}
pip_install --upgrade pip
pip_install "${TORCH_PINS[@]}"
if [ "$mode" = pinned ]; then
  pip_install -c "$LOCK" -e ".[$EXTRAS]"
  # Every package the pinned set names must be installed at exactly its pin: a drift (a pin
  # that the ranges make pip ignore, a package installed by hand) fails here, not in a user's
  # environment.
  "$VENV/bin/python" - "$LOCK" <<'EOF'
import sys
from importlib.metadata import PackageNotFoundError, version

bad = []
for line in open(sys.argv[1]):
    line = line.split("#")[0].strip()
    if not line:
        continue
    name, pinned = line.split("==")
    try:
        have = version(name)
    except PackageNotFoundError:
        continue  # a pin for a platform-specific dependency not needed here
    if have != pinned:
        bad.append(f"{name}: installed {have}, pinned {pinned}")
if bad:
    sys.exit("installed versions differ from " + sys.argv[1] + ":\n  " + "\n  ".join(bad))
EOF
else
  pip_install --upgrade --upgrade-strategy eager -e ".[$EXTRAS]"
fi
check_build_warnings
"$VENV/bin/python" -m pip check
"$VENV/bin/python" -c "import patchalign, torch, torchvision, open_clip; print('patchalign', patchalign.__version__, 'torch', torch.__version__, 'open_clip', open_clip.__version__)"
