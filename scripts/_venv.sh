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
# numba's cache, so JIT results survive between runs: one per state of the package's sources. numba
# notices a change to a kernel's own file only, not to the files whose functions it compiles in (the
# correlation intrinsics of match.py and lookup.py's bilinear read, inside rowmatch.py's kernels): with
# one cache for every state, a changed intrinsic went on being tested in its old form. Caches of other
# states unused for an hour are removed.
if [ -z "${NUMBA_CACHE_DIR:-}" ]; then
    cache_root="$repo_root/.venv/numba-cache"
    sources=$(cat "$repo_root"/daemon/prismdepth/*.py | sha256sum | cut -c1-16)
    if [ -d "$cache_root" ]; then
        find "$cache_root" -mindepth 1 -maxdepth 1 ! -name "$sources" -mmin +60 -exec rm -rf {} +
    fi
    export NUMBA_CACHE_DIR="$cache_root/$sources"
fi
cd "$repo_root"
