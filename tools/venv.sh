# Source this file (bash) to make sure the repo's environments exist and match requirements/*.txt:
#
#   source tools/venv.sh            .venv only (what the main job needs)
#   source tools/venv.sh --blender  .venv and every Blender of the add-on suite's matrix
#
# .venv        python3.11 + requirements/dev.txt (torch, bpy 5.0, tests): everything runs here.
# .venv-bpy42  python3.11 + requirements/bpy42.txt (bpy 4.2 LTS, our minimum)
# .venv-bpy45  python3.11 + requirements/bpy45.txt (bpy 4.5 LTS)
# .venv-bpy53  python3.13 + requirements/bpy53.txt (bpy 5.3, the current release; 5.1+ wheels are 3.13-only)
# The bpy environments only play Blender for tools/blender (WM_BPY_VENV); the worker stays .venv.
# Each is created when missing ($PYTHON overrides python3.11; $PYTHON313 overrides python3.13, else
# pyenv's newest 3.13) and installed in ONE pip command whenever its requirement files changed since
# its last successful install (a hash stamp lives inside). Up to date, it only hashes the files.

_wm_python313() {
    if [[ -n "${PYTHON313:-}" ]]; then echo "$PYTHON313"; return; fi
    if python3.13 -c '' 2>/dev/null; then echo python3.13; return; fi
    local root candidate
    root="$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"
    candidate="$(ls -d "$root"/versions/3.13*/bin/python3.13 2>/dev/null | sort -V | tail -n 1)"
    [[ -n "$candidate" ]] && echo "$candidate" && return
    echo "venv.sh: no Python 3.13 found (bpy 5.1+ needs it): install one or set PYTHON313" >&2
    return 1
}

_wm_ensure_env() {  # ROOT VENV PYTHON REQUIREMENTS [FILES HASHED...]
    local root="$1" venv="$2" python="$3" requirements="$4" stamp want
    shift 3
    stamp="$venv/.requirements.sha256"
    want="$(cd "$root" && sha256sum "$@" | sha256sum | cut -d' ' -f1)" || return 1
    if [[ ! -x "$venv/bin/python" ]]; then
        echo "venv.sh: creating $venv" >&2
        "$python" -m venv "$venv" || return 1
    fi
    if [[ "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
        echo "venv.sh: installing $requirements into $venv" >&2
        "$venv/bin/python" -m pip install -r "$root/$requirements" >&2 || return 1
        echo "$want" >"$stamp"
    fi
}

_wm_envs() {
    local root="$1" blender="$2" py311="${PYTHON:-python3.11}" py313
    _wm_ensure_env "$root" "$root/.venv" "$py311" requirements/dev.txt requirements/worker.txt || return 1
    [[ "$blender" == "--blender" ]] || return 0
    _wm_ensure_env "$root" "$root/.venv-bpy42" "$py311" requirements/bpy42.txt || return 1
    _wm_ensure_env "$root" "$root/.venv-bpy45" "$py311" requirements/bpy45.txt || return 1
    py313="$(_wm_python313)" || return 1
    _wm_ensure_env "$root" "$root/.venv-bpy53" "$py313" requirements/bpy53.txt || return 1
}

if ! _wm_envs "$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)" "${1:-}"; then
    unset -f _wm_python313 _wm_ensure_env _wm_envs
    return 1 2>/dev/null || exit 1
fi
unset -f _wm_python313 _wm_ensure_env _wm_envs
