#!/usr/bin/env bash
# Install prismdepth on a Raspberry Pi as the systemd service prismdepth.service.
#
#   sudo scripts/install-pi.sh [--dry-run] [--start] [--offline] [--no-camera] [--no-warm] [--python PY] [--root DIR]
#
# Idempotent: run it again after `git pull` to upgrade. It creates the system
# user prismdepth (groups video and gpio), a virtual environment in
# /opt/prismdepth that sees the system's site packages (Raspberry Pi OS ships
# picamera2 and libcamera's bindings only as apt packages, python3-picamera2),
# pip-installs this checkout into it, installs the unit and, when there is
# none yet, the default config /etc/prismdepth/prismdepth.toml, and fills
# numba's cache for the service (/var/cache/prismdepth/numba), so that its first
# start does not compile for minutes. It never overwrites that config.
# systemd/README.md explains the unit. In a chroot or container (systemd not
# running), the steps that talk to systemd or udev are shown, not run.
#
#   --dry-run     print every action, do none of them (no root needed)
#   --start       also start the service now (default: enable it, restart it
#                 if it was running, and print what to do before starting it)
#   --offline     pip install with --no-deps --no-index: every dependency must
#                 already be visible (apt packages, or PYTHONPATH in tests)
#   --no-camera   go on without python3-picamera2 (a system without Raspberry
#                 Pi's archive): an install for the replay or sim camera only
#   --no-warm     leave numba's cache empty (the first start then compiles)
#   --python PY   the interpreter the venv is made from (default /usr/bin/python3,
#                 the one python3-picamera2 is installed for)
#   --root DIR    install into DIR instead of / (tests): files are placed for
#                 real under DIR; steps that would change the machine itself
#                 (groups, user, ownership, systemctl) are shown, not run. The
#                 venv's scripts then point into DIR, so DIR is not an image.
set -euo pipefail

readonly SERVICE_USER=prismdepth
readonly SERVICE_GROUPS=(video gpio)
readonly VENV=/opt/prismdepth
readonly CONF_DIR=/etc/prismdepth
readonly CONF_FILE=$CONF_DIR/prismdepth.toml
readonly UNIT_DIR=/etc/systemd/system
readonly UNIT_NAME=prismdepth.service
readonly STATE_DIR=/var/lib/prismdepth
readonly CACHE_DIR=/var/cache/prismdepth

repo_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
dry_run=0
start=0
offline=0
no_camera=0
warm=1
python_bin=/usr/bin/python3
root=""

say() { printf 'install-pi: %s\n' "$*"; }
warn() { printf 'install-pi: warning: %s\n' "$*" >&2; }
die() {
    printf 'install-pi: error: %s\n' "$*" >&2
    exit 2
}
usage() {
    sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "$0"
}

while [ $# -gt 0 ]; do
    case $1 in
        --dry-run) dry_run=1 ;;
        --start) start=1 ;;
        --offline) offline=1 ;;
        --no-camera) no_camera=1 ;;
        --no-warm) warm=0 ;;
        --python)
            [ $# -ge 2 ] || die "--python needs an interpreter path, e.g. --python /usr/bin/python3"
            python_bin=$2
            shift
            ;;
        --root)
            [ $# -ge 2 ] || die "--root needs a directory, e.g. --root /tmp/pi-root"
            root=$2
            shift
            ;;
        -h | --help)
            usage
            exit 0
            ;;
        *) die "unknown option '$1'; expected --dry-run, --start, --offline, --no-camera, --no-warm, --python PY, --root DIR or --help" ;;
    esac
    shift
done

if [ -n "$root" ]; then
    [ "${root#/}" != "$root" ] || die "--root must be an absolute path, got '$root'"
    root=${root%/}
    [ -n "$root" ] || die "--root / is the machine itself: leave --root out to install for real"
    if [ "$dry_run" = 0 ] && [ ! -d "$root" ]; then
        die "--root $root does not exist; create it first (mkdir -p $root)"
    fi
fi
if [ "$dry_run" = 0 ] && [ -z "$root" ] && [ "$(id -u)" != 0 ]; then
    die "must be run as root to create the user and install the service; run: sudo $0 (or --dry-run to see the steps)"
fi

# Every change goes through one of these, so --dry-run can show it instead.
# run: a change under $root (files, the venv); done for real with --root.
# run_system: a change to the machine itself; only shown with --root.
show() {
    # The command as one shell line; only arguments that need it are quoted.
    local arg out=""
    for arg in "$@"; do
        if [[ $arg =~ ^[A-Za-z0-9_./:=,@%+-]+$ ]]; then
            out+="$arg "
        else
            out+="'${arg//\'/\'\\\'\'}' "
        fi
    done
    printf '%s\n' "${out% }"
}
run() {
    if [ "$dry_run" = 1 ]; then
        printf 'dry-run: %s\n' "$(show "$@")"
    else
        printf '+ %s\n' "$(show "$@")"
        "$@"
    fi
}
run_system() {
    if [ "$dry_run" = 1 ]; then
        printf 'dry-run: %s\n' "$(show "$@")"
    elif [ -n "$root" ]; then
        printf 'skipped (--root): %s\n' "$(show "$@")"
    else
        printf '+ %s\n' "$(show "$@")"
        "$@"
    fi
}
# run_running DAEMON: a request to the running systemd or udev; in a chroot or a
# container without it there is nobody to ask (systemd's own test, sd_booted()).
run_running() {
    local daemon=$1
    shift
    if [ "$dry_run" = 0 ] && [ -z "$root" ] && ! running "$daemon"; then
        printf 'skipped (%s is not running: a chroot or container): %s\n' "$daemon" "$(show "$@")"
    else
        run_system "$@"
    fi
}
running() {
    case $1 in
        systemd) [ -d /run/systemd/system ] ;;
        udev) [ -S /run/udev/control ] ;;
    esac
}

# -- checks that change nothing ----------------------------------------------------

command -v "$python_bin" >/dev/null 2>&1 \
    || die "$python_bin not found; install Python 3.10 or newer (apt-get install python3 python3-venv) or name another with --python"
"$python_bin" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
    || die "$python_bin is Python $("$python_bin" -c 'import platform; print(platform.python_version())'); prismdepth needs 3.10 or newer"
"$python_bin" -c 'import venv, ensurepip' 2>/dev/null \
    || die "$python_bin cannot make virtual environments; apt-get install python3-venv"
if ! "$python_bin" -c 'import picamera2' >/dev/null 2>&1; then
    if [ "$no_camera" = 1 ]; then
        warn "$python_bin cannot import picamera2 (python3-picamera2 is missing); going on as --no-camera asks: set [camera] backend = \"replay\" or \"sim\" in $CONF_FILE before starting"
    else
        die "$python_bin cannot import picamera2: python3-picamera2, from Raspberry Pi's archive, is missing; on Raspberry Pi OS run apt-get install python3-picamera2 and this again, or, for a replay or sim install without the camera, this again with --no-camera"
    fi
fi
if [ -z "$root" ]; then
    model=$(tr -d '\0' </proc/device-tree/model 2>/dev/null || true)
    case $model in
        *"Raspberry Pi"*) say "on a $model" ;;
        *) warn "this is not a Raspberry Pi (${model:-no /proc/device-tree/model}); installing anyway, but no camera will be found" ;;
    esac
fi

# -- groups and the user (the machine itself) --------------------------------------

for group in "${SERVICE_GROUPS[@]}"; do
    if [ -z "$root" ] && getent group "$group" >/dev/null; then
        say "group $group exists"
    else
        # Raspberry Pi OS has both, with udev rules giving them the camera and
        # GPIO devices; a group created here has no such rule yet.
        run_system groupadd --system "$group"
    fi
done
if [ -z "$root" ] && id -u "$SERVICE_USER" >/dev/null 2>&1; then
    say "user $SERVICE_USER exists"
else
    run_system useradd --system --user-group --home-dir "$STATE_DIR" --no-create-home \
        --shell /usr/sbin/nologin --comment "prismdepth depth daemon" "$SERVICE_USER"
fi
# Idempotent: adds only the groups the user is not in yet. The unit sets
# SupplementaryGroups= as well; this is for running it by hand (sudo -u).
run_system usermod --append --groups "$(
    IFS=,
    echo "${SERVICE_GROUPS[*]}"
)" "$SERVICE_USER"

# -- the venv and the package ------------------------------------------------------

venv=$root$VENV
if [ -x "$venv/bin/python" ]; then
    if ! grep -Eq '^include-system-site-packages *= *true' "$venv/pyvenv.cfg" 2>/dev/null; then
        die "$venv exists but does not see the system site packages (picamera2 would be missing); remove it (rm -r $venv) and run this again"
    fi
    say "venv $venv exists: keeping it"
else
    run "$python_bin" -m venv --system-site-packages "$venv"
fi

# Build from a copy of the checkout: pip builds in the source tree, and a
# sudo run would leave root-owned build/ and *.egg-info in the user's clone.
build_dir=$(mktemp -d "${TMPDIR:-/tmp}/prismdepth-install.XXXXXX")
trap 'rm -rf "$build_dir"' EXIT
run tar -C "$repo_root" --exclude=./.git --exclude=./.venv --exclude=./out --exclude=./build \
    --exclude=__pycache__ --exclude='*.egg-info' --exclude=.pytest_cache --exclude=.hypothesis \
    -cf "$build_dir/src.tar" .
run mkdir -p "$build_dir/src"
run tar -C "$build_dir/src" -xf "$build_dir/src.tar"

pip_args=(install --upgrade)
if [ "$offline" = 1 ]; then
    pip_args+=(--no-deps --no-index --no-build-isolation)
    # Without build isolation the venv's own setuptools builds the wheel; old
    # setuptools (< 70.1) needs the wheel package for that.
    if [ "$dry_run" = 0 ] && ! "$venv/bin/python" -c 'import importlib.util as u, sys
sys.exit(not (u.find_spec("setuptools") and (u.find_spec("wheel") or u.find_spec("setuptools.command.bdist_wheel"))))'; then
        die "--offline builds without downloading, but $venv/bin/python has no setuptools with wheel support; apt-get install python3-setuptools python3-wheel, or leave out --offline"
    fi
fi
# picamera2's apt packages (simplejpeg, python3-libcamera) are built against
# the system's numpy (1.24 on bookworm); a numpy 2 that pip put into the venv
# would shadow it and break `import picamera2` (picamera2 issues 1088, 1211).
system_numpy=$("$python_bin" -c 'import numpy; print(numpy.__version__)' 2>/dev/null || true)
if [ -n "$system_numpy" ]; then
    say "pinning numpy==$system_numpy, the system's, which python3-picamera2 is built against"
    if [ "$dry_run" = 1 ]; then
        printf 'dry-run: echo numpy==%s > %s\n' "$system_numpy" "$build_dir/constraints.txt"
    else
        printf 'numpy==%s\n' "$system_numpy" >"$build_dir/constraints.txt"
    fi
    pip_args+=(--constraint "$build_dir/constraints.txt")
fi
run "$venv/bin/python" -m pip "${pip_args[@]}" "$build_dir/src"

# -- the unit, the config, the directories -----------------------------------------

unit_src=$repo_root/systemd/$UNIT_NAME
unit_dest=$root$UNIT_DIR/$UNIT_NAME
unit_changed=1
if cmp -s "$unit_src" "$unit_dest"; then
    unit_changed=0
    say "$unit_dest is up to date"
else
    # The unit is ours and is replaced; local changes belong in a drop-in
    # (systemctl edit prismdepth), which this never touches.
    run install -D -m 0644 "$unit_src" "$unit_dest"
fi

conf_dest=$root$CONF_FILE
if [ -e "$conf_dest" ]; then
    say "$conf_dest exists: keeping it (the packaged default: $VENV/bin/prismdepth config default)"
else
    run install -d -m 0755 "$root$CONF_DIR"
    if [ "$dry_run" = 1 ]; then
        printf 'dry-run: %s config default > %s\n' "$venv/bin/prismdepth" "$conf_dest"
    else
        printf '+ %s config default > %s\n' "$venv/bin/prismdepth" "$conf_dest"
        "$venv/bin/prismdepth" config default >"$build_dir/prismdepth.toml"
        install -m 0644 "$build_dir/prismdepth.toml" "$conf_dest"
    fi
fi
if [ "$dry_run" = 1 ]; then
    printf 'dry-run: %s config check %s\n' "$venv/bin/prismdepth" "$conf_dest"
else
    printf '+ %s config check %s\n' "$venv/bin/prismdepth" "$conf_dest"
    "$venv/bin/prismdepth" config check "$conf_dest" >/dev/null \
        || die "$conf_dest is not a valid config (the message above says where); fix it and run this again"
fi

# systemd creates these at start (StateDirectory=, CacheDirectory=); creating
# them now lets tables be copied in before the first start, and numba's cache be filled.
run install -d -m 0755 "$root$STATE_DIR" "$root$CACHE_DIR"
if [ "$warm" = 1 ]; then
    # Kernels compile by type, not by table contents: the repository's sim tables (the
    # Pi's frame size) stand in for the rig's, which come later. The cache is keyed by
    # the installed sources (prismdepth/_numbacache.py), so it is the service's.
    run env NUMBA_CACHE_DIR="$root$CACHE_DIR/numba" "$venv/bin/prismdepth" warm --config "$conf_dest" \
        --tables "$repo_root/calib_tables/sim-default"
fi
# -R: the cache was just written by root.
run_system chown -R "$SERVICE_USER:$SERVICE_USER" "$STATE_DIR" "$CACHE_DIR"

# The daemon holds a CPU wake-up latency request ([pipeline] cpu_wakeup_latency_us)
# on /dev/cpu_dma_latency, root's only by default: its group may write it.
rules_src=$repo_root/systemd/60-prismdepth.rules
rules_dest=$root/etc/udev/rules.d/60-prismdepth.rules
if cmp -s "$rules_src" "$rules_dest"; then
    say "$rules_dest is up to date"
else
    run install -D -m 0644 "$rules_src" "$rules_dest"
fi
run_running udev udevadm control --reload
run_running udev udevadm trigger --sysname-match=cpu_dma_latency

# -- systemd -------------------------------------------------------------------------

if [ "$unit_changed" = 1 ] || [ "$dry_run" = 1 ] || [ -n "$root" ]; then
    run_running systemd systemctl daemon-reload
fi
run_system systemd-analyze verify "$UNIT_DIR/$UNIT_NAME"
run_system systemctl enable "$UNIT_NAME"
if [ "$start" = 1 ]; then
    # restart, not start: after an upgrade the new code must run.
    run_running systemd systemctl restart "$UNIT_NAME"
else
    # Restarts it only if it was running (an upgrade); a fresh install waits for tables.
    run_running systemd systemctl try-restart "$UNIT_NAME"
fi

say "done."
if [ "$start" = 0 ]; then
    cat <<EOF
Next:
  1. Put a calibration table set at $STATE_DIR/tables (the config's [tables] dir),
     with the service stopped (it holds the camera), from a directory the user can
     write (lgpio makes FIFOs in the current directory):
       cd $STATE_DIR && sudo -u $SERVICE_USER env NUMBA_CACHE_DIR=$CACHE_DIR/numba \\
           $VENV/bin/prismdepth calibrate --live --z 600:1200:100 --config $CONF_FILE
     or copy a set there and chown -R $SERVICE_USER: $STATE_DIR/tables.
  2. sudo systemctl start $UNIT_NAME
  3. journalctl -u prismdepth -f      (READY comes once tables, camera and Zenoh are up)
EOF
fi
