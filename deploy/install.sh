#!/usr/bin/env bash
# Install the Petrel HIL bridge as a service on the vehicle's onboard computer.
#
#   sudo deploy/install.sh            # into /opt/petrel-hil, units into /etc/systemd/system
#   deploy/install.sh --root DIR      # stage into DIR instead (no user, no systemctl)
#   options: --no-venv (copy files only), --no-enable (do not enable the units),
#            --user NAME (the service's user, default petrel: owns the signing key)
#
# What it does: copies this checkout to /opt/petrel-hil, makes its virtual environment
# and installs the project there (pip install .), creates the system user 'petrel',
# puts the example onboard configuration at /etc/petrel-hil/vehicle.toml (never over
# an existing one), makes the MAVLink signing key /etc/petrel-hil/mavlink.key (32 random
# bytes as 64 hex digits, mode 0600, owned by the service's user; never over an existing
# one), installs petrel-hil.service and petrel-can@.service, reloads
# systemd and enables petrel-can@can0 and petrel-hil. docs/deploy.md has the steps
# around it (kernel modules, bitrate, MAVLink endpoint, checks).
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
ROOT=""
VENV=1
ENABLE=1
SVC_USER=petrel
while (($#)); do
    case $1 in
        --root) ROOT=${2:?--root needs a folder}; ENABLE=0; shift 2 ;;
        --no-venv) VENV=0; shift ;;
        --no-enable) ENABLE=0; shift ;;
        --user) SVC_USER=${2:?--user needs a name}; shift 2 ;;
        *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
    esac
done
PREFIX=$ROOT/opt/petrel-hil
ETC=$ROOT/etc/petrel-hil
UNITS=$ROOT/etc/systemd/system
mkdir -p "$PREFIX" "$ETC" "$UNITS"
echo "install: $SRC -> $PREFIX"
# the project's files (not the developer's venv, runs or caches)
tar -C "$SRC" --exclude=./.venv --exclude=./runs --exclude=./.git --exclude='./.ci/.vm-venv' \
    --exclude='__pycache__' --exclude='*.egg-info' --exclude='.*_cache' -cf - . | tar -C "$PREFIX" -xf -
if ((VENV)); then
    python3 -m venv "$PREFIX/.venv"
    "$PREFIX/.venv/bin/pip" install --quiet "$PREFIX"
fi
if [[ -e $ETC/vehicle.toml ]]; then
    echo "install: keeping the existing $ETC/vehicle.toml"
else
    install -m 0644 "$SRC/configs/vehicle.toml" "$ETC/vehicle.toml"
fi
if [[ -z $ROOT ]]; then
    id "$SVC_USER" >/dev/null 2>&1 ||
        useradd --system --no-create-home --shell /usr/sbin/nologin "$SVC_USER"
fi
# the signing key: readable by the service's user alone, made before anything reads it
KEY=$ETC/mavlink.key
if [[ -e $KEY ]]; then
    echo "install: keeping the existing signing key $KEY"
else
    (
        umask 077
        head -c 32 /dev/urandom | od -An -v -tx1 | tr -d ' \n' >"$KEY.new"
        echo >>"$KEY.new"
    )
    [[ $(tr -d '\n' <"$KEY.new" | wc -c) -eq 64 ]] || { echo "install: no key made" >&2; exit 1; }
    mv "$KEY.new" "$KEY"
    echo "install: made the MAVLink signing key $KEY (hand it to the ground station: docs/deploy.md)"
fi
chmod 0600 "$KEY"
# root may give the key to the user; a staging run by that user already owns it
if [[ $(id -u) -eq 0 ]] && id "$SVC_USER" >/dev/null 2>&1; then
    chown "$SVC_USER:" "$KEY"
fi
if ! grep -Eq '^[[:space:]]*(key_file|signing)[[:space:]]*=' "$ETC/vehicle.toml"; then
    echo "install: $ETC/vehicle.toml has no [mavlink] key_file: hil run will refuse to start;" \
        "add key_file = \"/etc/petrel-hil/mavlink.key\" under [mavlink]" >&2
fi
install -m 0644 "$SRC/deploy/petrel-hil.service" "$SRC/deploy/petrel-can@.service" "$UNITS/"
chmod 0755 "$PREFIX/deploy/can-up"
if [[ -z $ROOT ]]; then
    systemctl daemon-reload
    if ((ENABLE)); then
        systemctl enable petrel-can@can0.service petrel-hil.service
        echo "install: enabled; start with: systemctl start petrel-hil (see docs/deploy.md)"
    fi
fi
echo "install: done"
