#!/usr/bin/env bash
# Creates .venv (Python 3.11) and makes it match requirements.lock exactly, then installs the
# project itself editable. Skips everything when the lock, pyproject and this script are unchanged
# since the last run.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv
stamp=$venv/.arcscan-synced
if [[ -f $stamp && $stamp -nt requirements.lock && $stamp -nt pyproject.toml && $stamp -nt tools/setup-python.sh ]]; then
  echo "python: .venv up to date"
  exit 0
fi
uv=$(command -v uv || true)
if [[ -z $uv ]]; then
  echo "python: installing uv"
  python3 -m pip install -q --user "uv==0.13.14" || python3 -m pip install -q "uv==0.13.14"
  # --user or not, the package knows where its binary went.
  uv=$(python3 -c "import uv; print(uv.find_uv_bin())")
fi
py=$(command -v python3.11 || command -v python3)
[[ -x $venv/bin/python ]] || "$uv" venv -q --python "$py" "$venv"
echo "python: syncing .venv with requirements.lock (first run downloads torch, several GB)"
# Bytecode compiled once here: where PYTHONDONTWRITEBYTECODE is set (containers, CI), every
# process would otherwise compile what it imports from source each time it starts (torch's
# import takes about twice the CPU), and hostd, the tests and the radiance stages start many.
"$uv" pip sync -q --compile-bytecode --python "$venv/bin/python" requirements.lock
"$uv" pip install -q --compile-bytecode --python "$venv/bin/python" --no-deps -e .
touch "$stamp"
