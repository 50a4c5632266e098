# Source this file (bash) to make sure the repo's .venv exists and matches requirements/*.txt.
#
# Creates .venv with python3.11 (override with $PYTHON) when missing, and installs
# requirements/dev.txt in one pip command whenever the requirements files changed since the
# last successful install (a hash stamp lives in .venv/). Up to date, it only hashes the files.

_wm_ensure_venv() {
    local root venv stamp want
    root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" || return 1
    venv="$root/.venv"
    stamp="$venv/.requirements.sha256"
    want="$(cd "$root" && sha256sum requirements/*.txt | sha256sum | cut -d' ' -f1)" || return 1

    if [[ ! -x "$venv/bin/python" ]]; then
        echo "venv.sh: creating $venv" >&2
        "${PYTHON:-python3.11}" -m venv "$venv" || return 1
    fi
    if [[ "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
        echo "venv.sh: installing requirements/dev.txt into $venv" >&2
        "$venv/bin/python" -m pip install -r "$root/requirements/dev.txt" >&2 || return 1
        echo "$want" >"$stamp"
    fi
}

_wm_ensure_venv || { unset -f _wm_ensure_venv; return 1 2>/dev/null || exit 1; }
unset -f _wm_ensure_venv
