#!/usr/bin/env bash
# Run the vcan suite on a real kernel's vcan0: this host's where its kernel has SocketCAN,
# otherwise a Debian kernel booted under QEMU (run_in_vm.sh).
#
#   tests/vcan/run.sh [extra pytest arguments]
#   tests/vcan/run.sh --host-check    exit 0 when this host can run the suite itself
#
# NEUROTRACK_PYTHON: the Python with the project installed (make passes .venv/bin/python).
# NEUROTRACK_VCAN=vm forces the VM, =host forces this host.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
python="${NEUROTRACK_PYTHON:-python3}"
mode="${NEUROTRACK_VCAN:-auto}"

kernel_has_socketcan() {
    "$python" -c 'import socket; socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()' 2>/dev/null
}

vcan0_is_up() {
    ip link show vcan0 2>/dev/null | grep -q "state UNKNOWN\|state UP\|,UP"
}

host_ready() {
    [[ "$mode" != vm ]] || return 1
    kernel_has_socketcan || return 1
    vcan0_is_up && return 0
    if [[ "$(id -u)" != 0 ]]; then
        echo "run.sh: this kernel has SocketCAN but vcan0 is missing; creating it needs root:" \
             "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0" >&2
        return 1
    fi
    modprobe vcan 2>/dev/null || true
    { ip link show vcan0 >/dev/null 2>&1 || ip link add dev vcan0 type vcan; } && ip link set up vcan0
}

if [[ "${1:-}" == --host-check ]]; then
    host_ready
    exit $?
fi

if host_ready; then
    echo "run.sh: using this host's vcan0" >&2
    cd "$repo"
    exec "$python" -m pytest -m vcan tests/vcan -p no:cacheprovider -ra "$@"
fi
[[ "$mode" != host ]] || { echo "run.sh: NEUROTRACK_VCAN=host, but this host cannot run the vcan suite" >&2; exit 2; }
exec bash "$here/run_in_vm.sh" "$@"
