# Sourced by scripts/demo and scripts/test: make sure ./.venv exists and holds
# prismdepth (editable) with its dev extras, installing only when pyproject.toml
# changed since the last install, so the second run starts at once.
set -euo pipefail
repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="${PRISMDEPTH_VENV:-$repo_root/.venv}"
python_bin="${PYTHON:-python3}"

if ! command -v "$python_bin" >/dev/null 2>&1; then
    echo "prismdepth: $python_bin not found; install Python 3.10 or newer (apt-get install python3 python3-venv)" >&2
    exit 2
fi
if [ ! -x "$venv/bin/python" ]; then
    echo "prismdepth: creating virtual environment in $venv" >&2
    "$python_bin" -m venv "$venv"
fi
stamp="$venv/.prismdepth-installed"
want=$(sha256sum "$repo_root/pyproject.toml" | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "prismdepth: installing prismdepth[dev] into $venv (first run takes a minute or two)" >&2
    "$venv/bin/python" -m pip install --quiet --upgrade pip
    "$venv/bin/python" -m pip install --quiet -e "$repo_root[dev]"
    echo "$want" > "$stamp"
fi
export PATH="$venv/bin:$PATH"
# numba's cache, so JIT results survive between runs. The package keys it by the state of its sources
# (prismdepth/_numbacache.py: $NUMBA_CACHE_DIR/<hash of every .py under daemon/prismdepth>) and removes other states.
# caches after an hour unused; here only the root is chosen.
export NUMBA_CACHE_DIR="${NUMBA_CACHE_DIR:-$repo_root/.venv/numba-cache}"
cd "$repo_root"
