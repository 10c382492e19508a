#!/usr/bin/env bash
# Create .venv with everything patchalign needs, including the Meta-World and MiniLM extras
# and the test tools. torch/torchvision are pinned and installed FIRST: open_clip needs a
# torchvision that imports, and an unpinned torch requirement resolved before them would pull
# several GB of CUDA wheels from the registry.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
.venv/bin/python -m pip install -q -e ".[metaworld,minilm,dev]"
.venv/bin/python -c "import patchalign, torch, torchvision, open_clip; print('patchalign', patchalign.__version__, 'torch', torch.__version__)"
