#!/usr/bin/env bash
# Boot a real Linux kernel with vcan under QEMU (virtme-ng) and run the vcan suite in it.
#
#   tests/vcan/run_in_vm.sh [extra pytest arguments]
#   NEUROTRACK_VM_COMMAND='python bench/...' tests/vcan/run_in_vm.sh   another command in the guest
#
# The guest sees the host's root file system (the repository is writable through
# --rwdir), creates vcan0, and runs `pytest -m vcan tests/vcan` with this host's
# Python. The exit code is pytest's. Needs: qemu-system-x86_64, a static busybox and
# a kernel image in /boot (Debian: qemu-system-x86 busybox-static linux-image-amd64),
# and vng (PyPI: virtme-ng).
# This script installs nothing. NEUROTRACK_VM_KERNEL picks another kernel image.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"

fail() {
    echo "run_in_vm.sh: $*" >&2
    exit 2
}

vng="$(dirname "${NEUROTRACK_PYTHON:-$repo/.venv/bin/python}")/vng"
[[ -x "$vng" ]] || vng="$(command -v vng || true)"
[[ -n "$vng" ]] || fail "'vng' not found: install virtme-ng (pip install virtme-ng)"
# vng runs its helpers (virtme-run) from PATH: those of the same installation (a venv's bin/).
export PATH="$(dirname "$vng"):$PATH"
command -v qemu-system-x86_64 >/dev/null 2>&1 || fail "'qemu-system-x86_64' not found: install qemu-system-x86"
command -v busybox >/dev/null 2>&1 || fail "'busybox' not found (virtme-ng builds its initramfs with it): install busybox-static"

kernel="${NEUROTRACK_VM_KERNEL:-}"
if [[ -z "$kernel" ]]; then
    kernel="$(find /boot -maxdepth 1 -name 'vmlinuz-*' 2>/dev/null | sort -V | tail -n 1)"
fi
[[ -n "$kernel" && -r "$kernel" ]] || fail "no readable kernel image /boot/vmlinuz-*: install linux-image-amd64"
version="${kernel##*/vmlinuz-}"
[[ -d "/lib/modules/$version" ]] || fail "no modules for $kernel in /lib/modules/$version (vcan is a module)"

python="${NEUROTRACK_PYTHON:-}"
if [[ -z "$python" && -x "$repo/.venv/bin/python" ]]; then python="$repo/.venv/bin/python"; fi
python="$("${python:-python3}" -c 'import sys; print(sys.executable)' 2>/dev/null || true)"
[[ -n "$python" ]] || fail "no python3 on PATH"
"$python" -c 'import can, cantools, pytest, drivers, service' 2>/dev/null \
    || fail "$python cannot import the project and its test tools: pip install -e '.[test]'"

extra=""
for arg in "$@"; do
    extra+=" $(printf '%q' "$arg")"
done

inner="modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0"
inner+=" && cd $(printf '%q' "$repo")"
if [[ -n "${NEUROTRACK_VM_COMMAND:-}" ]]; then  # e.g. bench/bench_small_board.py --in-vm: run from the repository
    inner+=" && PYTHONDONTWRITEBYTECODE=1 $NEUROTRACK_VM_COMMAND"
else
    inner+=" && PYTHONDONTWRITEBYTECODE=1 $(printf '%q' "$python") -m pytest -m vcan tests/vcan -p no:cacheprovider -ra${extra}"
fi

echo "run_in_vm.sh: booting $kernel (takes about 25 s)" >&2
exec "$vng" -r "$kernel" --disable-kvm --memory 2G --cpus 2 --rwdir "$repo" --exec "$inner"
