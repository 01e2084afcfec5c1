#!/usr/bin/env bash
# Build .venv310: a light Python 3.10 environment for the real Safety-Gymnasium adapter.
#
# Safety-Gymnasium 1.0.0 (the newest release) installs only on Python <= 3.10 and pins
# gymnasium 0.28-0.29, so it cannot live in the main .venv (Python 3.11, gymnasium >= 1.0).
# This environment holds safety-gymnasium, numpy, pytest and safemeta *without extras*: no torch
# (a multi-GB CUDA download for 3.10 here) and none of safemeta's MuJoCo locomotion, which needs
# gymnasium >= 1.0. It runs tests/tasks/test_safety_gymnasium_adapter.py.
#
# Usage:  bash scripts/setup_py310_adapter_env.sh [VENV_DIR]      (default .venv310)
# Then:   .venv310/bin/python -m pytest -q tests/tasks/test_safety_gymnasium_adapter.py
#         (the whole file, slow test included: about 30-60 s, nearly all of it in
#         Safety-Gymnasium's resets).
# Environment: PYTHON310=/path/to/python3.10 picks the interpreter (default: python3.10 on PATH,
# then pyenv's 3.10.x).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${1:-.venv310}"

find_python310() {
    if [[ -n "${PYTHON310:-}" ]]; then echo "$PYTHON310"; return 0; fi
    if command -v python3.10 >/dev/null 2>&1 && python3.10 --version >/dev/null 2>&1; then
        command -v python3.10; return 0
    fi
    local p
    for p in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.10*/bin/python3.10; do
        if [[ -x "$p" ]]; then echo "$p"; return 0; fi
    done
    return 1
}

if ! PY=$(find_python310); then
    echo "setup_py310_adapter_env: no Python 3.10 interpreter found (set PYTHON310=...);" \
         "the Safety-Gymnasium adapter test cannot run on this machine." >&2
    exit 3
fi
echo "setup_py310_adapter_env: using $PY ($("$PY" --version 2>&1)) -> $VENV"
start=$(date +%s)
test -x "$VENV/bin/python" || "$PY" -m venv "$VENV"
# Keep the environment out of git (Python >= 3.13's venv does this by itself).
echo "*" > "$VENV/.gitignore"
"$VENV/bin/python" -m pip install --quiet --upgrade pip
# safety-gymnasium 1.0.0 pins gymnasium 0.28.1, mujoco 2.3.3 and (through gymnasium-robotics
# 1.2.2) numpy < 1.24, so numpy 1.23.5 is installed.
"$VENV/bin/python" -m pip install --quiet "safety-gymnasium==1.0.0" "numpy<2" pytest pytest-timeout
# safemeta with no extras: only its core dependencies, never torch. If pyproject.toml asks for
# numpy >= 1.24, pip reports a "dependency conflict" with numpy 1.23.5 here; the adapter, the task
# layer and their tests work with it (checked by the adapter test).
"$VENV/bin/python" -m pip install --quiet --no-deps -e .
"$VENV/bin/python" -m pip install --quiet scipy pyyaml rich
if "$VENV/bin/python" -c "import torch" 2>/dev/null; then
    echo "setup_py310_adapter_env: torch is installed in $VENV, which this environment must not need" >&2
fi
"$VENV/bin/python" -c "import safety_gymnasium, safemeta.tasks.safety_gymnasium; print('setup_py310_adapter_env: safety-gymnasium', safety_gymnasium.__version__, 'imports')" 2>&1 | grep -v Adroit
end=$(date +%s)
echo "setup_py310_adapter_env: done in $((end - start)) s; size $(du -sh "$VENV" | cut -f1)"
