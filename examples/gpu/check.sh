#!/usr/bin/env bash
# The CUDA checks of trnet on a GPU machine, in under 10 minutes: tests/test_cuda.py and
# tests/test_device.py, then `trnet bench --device cuda --quick`, whose table is printed and
# written to $OUT/bench-cuda.json. Needs only the repository: a torch that already sees CUDA is
# used as it is; otherwise a venv (.venv-gpu) gets `pip install torch==2.13.0` and `pip install
# -e .[dev]` (from PyPI or a configured mirror; nothing else is downloaded).
#
#   bash examples/gpu/check.sh            # OUT defaults to ./gpu-check
#   OUT=/tmp/gpu bash examples/gpu/check.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${OUT:-./gpu-check}"
mkdir -p "$OUT"
PY="${PYTHON:-python3}"

has_cuda() { "$1" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' \
             >/dev/null 2>&1; }
has_trnet() { "$1" -c 'import trnet, pytest, hypothesis' >/dev/null 2>&1; }

if has_cuda "$PY" && has_trnet "$PY"; then
    echo "using $("$PY" -c 'import sys; print(sys.executable)') (torch with CUDA, trnet installed)"
elif has_cuda "$PY"; then
    echo "torch with CUDA found; installing trnet (editable, [dev]) beside it"
    timeout 300 "$PY" -m pip install -q -e '.[dev]'
else
    if [ ! -x .venv-gpu/bin/python ]; then
        "$PY" -m venv .venv-gpu
    fi
    PY=.venv-gpu/bin/python
    if ! has_cuda "$PY"; then
        timeout 420 "$PY" -m pip install -q torch==2.13.0
    fi
    has_trnet "$PY" || timeout 300 "$PY" -m pip install -q -e '.[dev]'
    has_cuda "$PY" || { echo "check.sh: torch.cuda.is_available() is False in $PY: expected" \
                        "a CUDA machine with a CUDA build of torch" >&2; exit 2; }
fi

"$PY" - <<'PYEOF'
import torch
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, "
      f"{torch.cuda.device_count()} GPU(s): {torch.cuda.get_device_name(0)}")
PYEOF

status=0
echo "== tests (tests/test_cuda.py tests/test_device.py)"
timeout 300 "$PY" -m pytest -q -p no:cacheprovider -m 'slow or not slow' \
    tests/test_cuda.py tests/test_device.py 2>&1 | tee "$OUT/tests.txt" || status=1

echo "== trnet bench --device cuda --quick"
timeout 240 "$PY" -m trnet bench --device cuda --quick --json "$OUT/bench-cuda.json" \
    2>&1 | tee "$OUT/bench-cuda.txt" || status=1

echo "== wrote $OUT/tests.txt, $OUT/bench-cuda.txt, $OUT/bench-cuda.json (exit $status)"
exit $status
