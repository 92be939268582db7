#!/usr/bin/env bash
# Integration check with a real LeRobot 0.4.4, in its own virtual environment (lerobot is never a
# dependency of the unit suite). Usage: bash tests/lerobot_venv.sh [WORKDIR]
#  1. a fresh venv with lerobot==0.4.4 (it brings its own torch < 2.11 and rerun-sdk < 0.27);
#  2. rsclviz installed into it the README's way (pip install <path to rsclviz>): lerobot's torch
#     and rerun-sdk must stay, and pip check must be clean;
#  3. tests/lerobot_check.py: lerobot reads rsclviz-written datasets frame for frame;
#  4. tests/lerobot_policy_check.py: ACT and Diffusion trained by lerobot-train, then rsclviz
#     analyze / extract on their checkpoints (complete reports, embeddings equal to lerobot's API).
# LEROBOT_VENV=DIR reuses an existing venv that already has lerobot 0.4.4. pip runs with
# --no-compile: byte-compiling all of lerobot's 8 GB (its CUDA torch) at install costs more
# (install 219 s against 375 on a 2-core machine) than compiling, once, what the check's ~15
# processes import. "Once" needs bytecode writes allowed: where PYTHONDONTWRITEBYTECODE is set, as
# on these machines, every process compiled torch and lerobot from source again (each rsclviz
# command took 37-58 s, 37 s for one that only fails on a bad option; an import of torch and
# lerobot 22 s each time against 8 s once cached), so this script unsets it for its own processes.
set -euo pipefail
unset PYTHONDONTWRITEBYTECODE
cd "$(dirname "$0")/.."
repo="$(pwd)"
work="${1:-$(mktemp -d)}"
mkdir -p "$work"
venv="${LEROBOT_VENV:-$work/venv}"
t0=$(date +%s)
if [ ! -x "$venv/bin/python" ]; then python3 -m venv "$venv"; fi
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-compile "lerobot==0.4.4" 2> >(grep -v "^WARNING: Location" >&2)
versions() { "$venv/bin/python" -c "import importlib.metadata as m; print(*(p + '==' + m.version(p) for p in ('torch', 'rerun-sdk', 'numpy', 'lerobot')))"; }
before="$(versions)"
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-compile "$repo" 2> >(grep -v "^WARNING: Location" >&2)
after="$(versions)"
echo "lerobot venv: $after; rsclviz installed beside it ($(( $(date +%s) - t0 )) s)"
if [ "$before" != "$after" ]; then
  echo "FAIL: installing rsclviz changed lerobot's environment: $before -> $after"; exit 1
fi
"$venv/bin/pip" check
cd "$work"   # run the installed rsclviz, not the checkout
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
"$venv/bin/python" "$repo/tests/lerobot_check.py" "$work/dataset-check" --make
"$venv/bin/python" "$repo/tests/lerobot_policy_check.py" "$work/policy-check"
echo "lerobot integration: passed in $(( $(date +%s) - t0 )) s"
