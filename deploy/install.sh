#!/usr/bin/env bash
# Install the Petrel HIL bridge as a service on the vehicle's onboard computer.
#
#   sudo deploy/install.sh            # into /opt/petrel-hil, units into /etc/systemd/system
#   deploy/install.sh --root DIR      # stage into DIR instead (no user, no systemctl)
#   options: --no-venv (copy files only), --no-enable (do not enable the units)
#
# What it does: copies this checkout to /opt/petrel-hil, makes its virtual environment
# and installs the project there (pip install .), creates the system user 'petrel',
# puts the example onboard configuration at /etc/petrel-hil/vehicle.toml (never over
# an existing one), installs petrel-hil.service and petrel-can@.service, reloads
# systemd and enables petrel-can@can0 and petrel-hil. docs/deploy.md has the steps
# around it (kernel modules, bitrate, MAVLink endpoint, checks).
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
ROOT=""
VENV=1
ENABLE=1
while (($#)); do
    case $1 in
        --root) ROOT=${2:?--root needs a folder}; ENABLE=0; shift 2 ;;
        --no-venv) VENV=0; shift ;;
        --no-enable) ENABLE=0; shift ;;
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
install -m 0644 "$SRC/deploy/petrel-hil.service" "$SRC/deploy/petrel-can@.service" "$UNITS/"
chmod 0755 "$PREFIX/deploy/can-up"
if [[ -z $ROOT ]]; then
    id petrel >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin petrel
    systemctl daemon-reload
    if ((ENABLE)); then
        systemctl enable petrel-can@can0.service petrel-hil.service
        echo "install: enabled; start with: systemctl start petrel-hil (see docs/deploy.md)"
    fi
fi
echo "install: done"
