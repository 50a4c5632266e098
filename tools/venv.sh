# Source this file (bash) to make sure the repo's environments exist and match requirements/*.txt.
#
# .venv        python3.11 + requirements/dev.txt (torch, bpy 5.0, tests): everything runs here.
# .venv-bpy42  python3.11 + requirements/bpy42.txt (bpy 4.2 LTS): the add-on suite's second Blender.
# Each is created when missing (python3.11, override with $PYTHON) and installed in ONE pip command
# whenever its requirements changed since the last successful install (a hash stamp lives inside).
# Up to date, it only hashes the files.

_wm_ensure_env() {
    local root="$1" venv="$2" requirements="$3" stamp want
    stamp="$venv/.requirements.sha256"
    want="$(cd "$root" && sha256sum requirements/*.txt | sha256sum | cut -d' ' -f1)" || return 1
    if [[ ! -x "$venv/bin/python" ]]; then
        echo "venv.sh: creating $venv" >&2
        "${PYTHON:-python3.11}" -m venv "$venv" || return 1
    fi
    if [[ "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
        echo "venv.sh: installing $requirements into $venv" >&2
        "$venv/bin/python" -m pip install -r "$root/$requirements" >&2 || return 1
        echo "$want" >"$stamp"
    fi
}

_wm_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if ! _wm_ensure_env "$_wm_root" "$_wm_root/.venv" requirements/dev.txt \
    || ! _wm_ensure_env "$_wm_root" "$_wm_root/.venv-bpy42" requirements/bpy42.txt; then
    unset -f _wm_ensure_env; unset _wm_root
    return 1 2>/dev/null || exit 1
fi
unset -f _wm_ensure_env; unset _wm_root
