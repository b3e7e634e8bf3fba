#!/usr/bin/env bash
# The device check in one command (docs/GPU.md): pick or install the Python environment, then run
# python -m benchmarks.device_check (GPU tests, CUDA benchmarks, one markdown table; the CPU half where no GPU is found).
#
#   benchmarks/device_check.sh [--write-docs]      (GSFF_DEVICE_CHECK_WRITE_DOCS=1 does the same as --write-docs)
#
# Environment, in this order: GSFF_DEVICE_CHECK_PYTHON (an interpreter, used as it is); else .venv or
# .venv-device-check when torch and gsff_plugin import in it; else python3 as it is when
# GSFF_DEVICE_CHECK_SKIP_INSTALL=1; else a new .venv (.venv-device-check beside a .venv that does not work)
# installed the README's way plus the triton extra. A failed install is reported as a table and exits 1.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export GSFF_DEVICE_CHECK_START="${GSFF_DEVICE_CHECK_START:-$(date +%s)}"

works() { "$1" -c "import torch, gsff_plugin" >/dev/null 2>&1; }

if [ -n "${GSFF_DEVICE_CHECK_PYTHON:-}" ]; then
    python="$GSFF_DEVICE_CHECK_PYTHON"
    note="given interpreter $python"
elif [ -x .venv/bin/python ] && works .venv/bin/python; then
    python=.venv/bin/python
    note="reused .venv"
elif [ -x .venv-device-check/bin/python ] && works .venv-device-check/bin/python; then
    python=.venv-device-check/bin/python
    note="reused .venv-device-check"
elif [ "${GSFF_DEVICE_CHECK_SKIP_INSTALL:-0}" = 1 ]; then
    python="$(command -v python3)"
    note="install skipped (GSFF_DEVICE_CHECK_SKIP_INSTALL=1), $python"
else
    # A .venv that does not work is left alone: the check installs beside it.
    venv=.venv
    if [ -e .venv ]; then venv=.venv-device-check; fi
    log="$(mktemp -t gsff-device-check-install.XXXXXX)"
    began=$(date +%s)
    echo "device check: installing into $venv (log $log)"
    if { python3 -m venv "$venv" \
        && "$venv/bin/pip" install --no-input "torch==2.14.1" "torchvision==0.29.1" -e ".[dev,triton]"; } \
        >"$log" 2>&1 && works "$venv/bin/python"; then
        python="$venv/bin/python"
        note="installed $venv (torch==2.14.1, torchvision==0.29.1, .[dev,triton]) in $(( $(date +%s) - began )) s"
    else
        tail_line="$(tail -n 1 "$log" | tr '|' '/' | cut -c1-200)"
        printf '| part | measure | measured | target | paper (RTX 4090) | status |\n'
        printf '|---|---|---|---|---|---|\n'
        printf '| install | pip install into %s (log %s) | %s |  |  | FAIL |\n' "$venv" "$log" "$tail_line"
        exit 1
    fi
fi

export GSFF_DEVICE_CHECK_INSTALL="$note"
exec "$python" -m benchmarks.device_check "$@"
