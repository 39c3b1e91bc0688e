#!/usr/bin/env bash
# Install driftd on the car: user, virtual environment, package, config, command key, systemd units, udev rules.
#
#   sudo systemd/install.sh [options]
#
# Options:
#   --source DIR      install the package from this checkout (default: the checkout holding this script)
#   --wheel FILE      install this wheel instead of the checkout
#   --config FILE     config to copy to /etc/driftd/car.toml when none is there (default: <source>/config/car.toml)
#   --python EXE      interpreter for the venv (default: python3; must be >= 3.10, see docs/deploy.md)
#   --prefix DIR      install root of the venv and docs (default: /opt/driftd; the units are rewritten to match)
#   --no-router       do not enable driftd-router.service (the Zenoh router on the car)
#   --can IFACE       enable driftd-can@IFACE.service (bring the CAN link up at boot), e.g. --can can0
#   --jetson          install the Jetson GPU drop-in (CUDA for the ZED SDK); automatic when /etc/nv_tegra_release
#                     exists and no DESTDIR is set; --no-jetson to refuse it
#   --start           (re)start the enabled units at the end
#   --no-user         do not create the driftd user or change file owners
#   --no-pip          do not create the venv or install the package
#   --no-systemctl    do not call systemctl or udevadm
#   -h, --help        this text
#
# Environment:
#   DESTDIR=/some/dir     stage every file under this root; implies --no-user --no-pip --no-systemctl (those act on
#                         the running system, and a venv cannot be moved after creation)
#   DRIFTD_INSTALL_DRY=1  the same three --no-* options without a DESTDIR (tests)
#
# Safe to run again: files whose content is already in place are not touched (not even their time stamps); the
# config and the command key are created only when absent, so an edited config or a distributed key survive.
set -euo pipefail
# The venv and units must be readable by the driftd user whatever root's umask is; secrets set their own modes.
umask 022

SCRIPT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
SOURCE_DIR="$(cd "$SCRIPT_DIR/.." && pwd)"
WHEEL=""
CONFIG=""
PYTHON="python3"
PREFIX="/opt/driftd"
ENABLE_ROUTER=1
CAN_IFACES=()
START=0
JETSON=auto
DO_USER=1
DO_PIP=1
DO_SYSTEMCTL=1
DESTDIR="${DESTDIR:-}"
DESTDIR="${DESTDIR%/}"
SERVICE_USER="driftd"
SERVICE_GROUPS=(dialout video plugdev)

die() { echo "install.sh: error: $*" >&2; exit 1; }
say() { echo "install.sh: $*"; }
usage() { sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d; s/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --source) [ $# -ge 2 ] || die "--source needs a directory"; SOURCE_DIR="$2"; shift 2 ;;
        --wheel) [ $# -ge 2 ] || die "--wheel needs a file"; WHEEL="$2"; shift 2 ;;
        --config) [ $# -ge 2 ] || die "--config needs a file"; CONFIG="$2"; shift 2 ;;
        --python) [ $# -ge 2 ] || die "--python needs an interpreter"; PYTHON="$2"; shift 2 ;;
        --prefix) [ $# -ge 2 ] || die "--prefix needs a directory"; PREFIX="${2%/}"; shift 2 ;;
        --no-router) ENABLE_ROUTER=0; shift ;;
        --can) [ $# -ge 2 ] || die "--can needs an interface name"; CAN_IFACES+=("$2"); shift 2 ;;
        --jetson) JETSON=1; shift ;;
        --no-jetson) JETSON=0; shift ;;
        --start) START=1; shift ;;
        --no-user) DO_USER=0; shift ;;
        --no-pip) DO_PIP=0; shift ;;
        --no-systemctl) DO_SYSTEMCTL=0; shift ;;
        -h|--help) usage; exit 0 ;;
        *) die "unknown option '$1' (see --help)" ;;
    esac
done

if [ -n "$DESTDIR" ] || [ "${DRIFTD_INSTALL_DRY:-0}" = "1" ]; then
    DO_USER=0; DO_PIP=0; DO_SYSTEMCTL=0
fi
if [ "$JETSON" = auto ]; then
    if [ -z "$DESTDIR" ] && [ -e /etc/nv_tegra_release ]; then JETSON=1; else JETSON=0; fi
fi
case "$PREFIX" in /*) ;; *) die "--prefix must be an absolute path, got '$PREFIX'" ;; esac
for iface in "${CAN_IFACES[@]+"${CAN_IFACES[@]}"}"; do
    [[ "$iface" =~ ^[A-Za-z0-9_.-]+$ ]] || die "--can: '$iface' is not an interface name"
done

# --- inputs, checked before anything is changed ---------------------------------------------------------------
[ -d "$SOURCE_DIR" ] || die "source checkout '$SOURCE_DIR' does not exist"
for f in driftd.service driftd-router.service driftd-can@.service 99-driftd.rules jetson-gpu.conf; do
    [ -f "$SOURCE_DIR/systemd/$f" ] || die "'$SOURCE_DIR/systemd/$f' is missing (is --source a driftd checkout?)"
done
CONFIG_DST="$DESTDIR/etc/driftd/car.toml"
if [ ! -e "$CONFIG_DST" ]; then
    if [ -z "$CONFIG" ]; then
        CONFIG="$SOURCE_DIR/config/car.toml"
        [ -f "$CONFIG" ] || die "no config to install: '$CONFIG' does not exist and /etc/driftd/car.toml is absent;" \
            "pass --config FILE with the car's config"
    fi
    [ -f "$CONFIG" ] || die "--config '$CONFIG' does not exist"
fi
if [ -n "$WHEEL" ]; then
    [ -f "$WHEEL" ] || die "--wheel '$WHEEL' does not exist"
    case "$WHEEL" in /*) ;; *) WHEEL="$(pwd)/$WHEEL" ;; esac
fi
if [ "$DO_USER" = 1 ] || [ "$DO_SYSTEMCTL" = 1 ]; then
    [ "$(id -u)" = 0 ] || die "run as root (sudo), or pass --no-user --no-pip --no-systemctl / set DESTDIR"
fi
if [ "$DO_PIP" = 1 ]; then
    command -v "$PYTHON" >/dev/null 2>&1 || die "interpreter '$PYTHON' not found (--python EXE)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
        || die "$("$PYTHON" -V 2>&1) is too old: driftd needs Python >= 3.10 (JetPack 5 ships 3.8; see docs/deploy.md)"
    "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
        || die "'$PYTHON' lacks venv/ensurepip (Debian/Ubuntu: apt-get install python3-venv or python3.X-venv)"
fi

# --- helpers ---------------------------------------------------------------------------------------------------
# put_file SRC DST MODE: install SRC at DST (mode MODE) unless DST already has that content and mode.
put_file() {
    local src="$1" dst="$2" mode="$3"
    if [ -f "$dst" ] && cmp -s "$src" "$dst"; then
        if [ "$(stat -c '%a' "$dst")" != "${mode#0}" ]; then chmod "$mode" "$dst"; say "mode fixed $dst"; fi
        return 0
    fi
    install -D -m "$mode" "$src" "$dst"
    say "installed $dst"
}

# put_dir DIR MODE: create DIR (and parents) with MODE unless it exists.
put_dir() {
    local dir="$1" mode="$2"
    if [ -d "$dir" ]; then return 0; fi
    install -d -m "$mode" "$dir"
    say "created $dir/"
}

# own OWNER:GROUP PATH: chown only when managing the system and the owner differs.
own() {
    [ "$DO_USER" = 1 ] || return 0
    local want="$1" path="$2"
    if [ "$(stat -c '%U:%G' "$path")" != "$want" ]; then chown "$want" "$path"; say "owner $want $path"; fi
}

TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

# --- user and groups -------------------------------------------------------------------------------------------
if [ "$DO_USER" = 1 ]; then
    for g in "${SERVICE_GROUPS[@]}"; do
        getent group "$g" >/dev/null || { groupadd --system "$g"; say "created group $g"; }
    done
    if ! getent passwd "$SERVICE_USER" >/dev/null; then
        useradd --system --user-group --home-dir /var/lib/driftd --no-create-home --shell /usr/sbin/nologin \
            --groups "$(IFS=,; echo "${SERVICE_GROUPS[*]}")" --comment "driftd car runtime" "$SERVICE_USER"
        say "created user $SERVICE_USER (groups ${SERVICE_GROUPS[*]})"
    else
        for g in "${SERVICE_GROUPS[@]}"; do
            id -nG "$SERVICE_USER" | tr ' ' '\n' | grep -qx "$g" || { usermod -aG "$g" "$SERVICE_USER"; say "added $SERVICE_USER to $g"; }
        done
    fi
fi

# --- virtual environment and package ---------------------------------------------------------------------------
VENV="$PREFIX/venv"
if [ "$DO_PIP" = 1 ]; then
    if [ ! -x "$VENV/bin/python" ]; then
        "$PYTHON" -m venv "$VENV"
        "$VENV/bin/python" -m pip install --quiet --upgrade pip
        say "created venv $VENV"
    fi
    if [ -n "$WHEEL" ]; then
        "$VENV/bin/python" -m pip install --quiet "$WHEEL"
    else
        "$VENV/bin/python" -m pip install --quiet "$SOURCE_DIR"
    fi
    [ -x "$VENV/bin/driftd" ] || die "pip ran but $VENV/bin/driftd is missing (console script 'driftd' in pyproject)"
    say "package installed in $VENV"
else
    say "skipped venv and pip ($VENV)"
fi
if [ -f "$SOURCE_DIR/docs/deploy.md" ]; then
    put_file "$SOURCE_DIR/docs/deploy.md" "$DESTDIR$PREFIX/docs/deploy.md" 0644
fi

# --- /etc/driftd: config, router endpoint, command key ---------------------------------------------------------
put_dir "$DESTDIR/etc/driftd" 0750
own "root:$SERVICE_USER" "$DESTDIR/etc/driftd"
if [ -e "$CONFIG_DST" ]; then
    say "kept $CONFIG_DST (exists; never overwritten)"
else
    install -m 0640 "$CONFIG" "$CONFIG_DST"
    say "installed $CONFIG_DST from $CONFIG"
fi
own "root:$SERVICE_USER" "$CONFIG_DST"

ROUTER_ENV="$DESTDIR/etc/driftd/router.env"
cat > "$TMP/router.env" <<'EOF'
# Where the Zenoh router on the car listens (driftd-router.service). Loopback: only programs on the car connect.
# The daemon connects to tcp/127.0.0.1:7448 (car.toml [telemetry] connect): keep a listener on that address.
# To watch from a laptop (`driftd watch --connect tcp/CAR:7448`), listen on every interface (loopback included):
#DRIFTD_ROUTER_LISTEN=tcp/0.0.0.0:7448
# or on loopback and the car's Wi-Fi address only:
#DRIFTD_ROUTER_EXTRA=--listen tcp/192.168.1.20:7448
DRIFTD_ROUTER_LISTEN=tcp/127.0.0.1:7448
EOF
# The router.env of earlier versions listened on 7447, where the daemon no longer connects: replaced when unedited.
OLD_ROUTER_LISTEN='DRIFTD_ROUTER_LISTEN=tcp/127.0.0.1:7447'
if [ ! -e "$ROUTER_ENV" ]; then
    install -m 0644 "$TMP/router.env" "$ROUTER_ENV"
    say "installed $ROUTER_ENV"
elif [ "$(grep -v -e '^#' -e '^$' "$ROUTER_ENV")" = "$OLD_ROUTER_LISTEN" ]; then
    install -m 0644 "$TMP/router.env" "$ROUTER_ENV"
    say "updated $ROUTER_ENV (the router moved from port 7447 to 7448, where the daemon connects)"
elif ! grep -q -e '^DRIFTD_ROUTER_[A-Z]*=.*127\.0\.0\.1:7448' -e '^DRIFTD_ROUTER_LISTEN=tcp/0\.0\.0\.0:7448' "$ROUTER_ENV"; then
    say "warning: $ROUTER_ENV does not listen on tcp/127.0.0.1:7448, where the daemon connects (docs/deploy.md, 8)"
fi

KEY="$DESTDIR/etc/driftd/cmd.key"
if [ -e "$KEY" ]; then
    say "kept $KEY (exists)"
else
    # 32 random bytes as 64 hex digits and a newline; umask so the key is never readable by others, not even briefly.
    (umask 077 && od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$KEY" && echo >> "$KEY")
    chmod 0600 "$KEY"
    say "created $KEY (copy it to the machines allowed to command the car)"
fi
own "$SERVICE_USER:$SERVICE_USER" "$KEY"

# --- systemd units and udev rules ------------------------------------------------------------------------------
UNITS=(driftd.service driftd-router.service driftd-can@.service)
for unit in "${UNITS[@]}"; do
    sed "s#/opt/driftd#$PREFIX#g" "$SOURCE_DIR/systemd/$unit" > "$TMP/$unit"
    put_file "$TMP/$unit" "$DESTDIR/etc/systemd/system/$unit" 0644
done
if [ "$JETSON" = 1 ]; then
    put_file "$SOURCE_DIR/systemd/jetson-gpu.conf" "$DESTDIR/etc/systemd/system/driftd.service.d/jetson-gpu.conf" 0644
fi
put_file "$SOURCE_DIR/systemd/99-driftd.rules" "$DESTDIR/etc/udev/rules.d/99-driftd.rules" 0644

if [ "$DO_SYSTEMCTL" = 1 ]; then
    systemctl daemon-reload
    ENABLE=(driftd.service)
    [ "$ENABLE_ROUTER" = 1 ] && ENABLE+=(driftd-router.service)
    for iface in "${CAN_IFACES[@]+"${CAN_IFACES[@]}"}"; do ENABLE+=("driftd-can@$iface.service"); done
    systemctl enable --quiet "${ENABLE[@]}"
    say "enabled ${ENABLE[*]}"
    if command -v udevadm >/dev/null 2>&1; then
        udevadm control --reload
        udevadm trigger --action=add --subsystem-match=tty --subsystem-match=usb --subsystem-match=video4linux \
            --subsystem-match=hidraw
    fi
    if [ "$START" = 1 ]; then
        systemctl restart "${ENABLE[@]}"
        say "started ${ENABLE[*]}"
    fi
else
    say "skipped systemctl/udevadm (enable by hand: systemctl daemon-reload && systemctl enable driftd.service)"
fi
say "done"
