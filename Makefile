# neurotrack: the two commands of the README are `make run` and `make test`;
# both set up what they need on a fresh machine first.
#
# Everything runs in the project's own virtual environment, $(VENV), made from the
# first `python3` >= 3.11 on PATH; nothing is ever installed into the system Python
# (Debian 12, Ubuntu 23.04+ and Raspberry Pi OS refuse that: PEP 668). A second
# `make` reuses it; a changed pyproject.toml updates it. Reach it afterwards with
# `.venv/bin/neurotrack ...`, or `. .venv/bin/activate` and then `neurotrack ...`.
PYTHON ?= python3
VENV ?= .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.neurotrack-installed
VM_DEBS := qemu-system-x86 linux-image-amd64 busybox-static can-utils iproute2 kmod

.PHONY: setup run test test-tools lint typecheck unit vcan vm-setup bench mutation clean-venv

setup: $(STAMP)

# The venv: Debian's python3 makes one only with python3-venv installed (ensurepip);
# as root that is installed here, otherwise the one line says what to run.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
	  || { echo "neurotrack needs Python >= 3.11 as '$(PYTHON)' on PATH (found: $$($(PYTHON) --version 2>&1))"; exit 1; }
	@if [ ! -x $(VPY) ]; then \
	  rm -rf $(VENV); \
	  if ! $(PYTHON) -c 'import ensurepip, venv' 2>/dev/null; then \
	    if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	      echo "installing python3-venv (Debian's python3 needs it to make a virtual environment)"; \
	      DEBIAN_FRONTEND=noninteractive apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null; \
	    else echo "$(PYTHON) cannot make a virtual environment: sudo apt-get install python3-venv"; exit 1; fi; \
	  fi; \
	  echo "making the project's virtual environment $(VENV) from $$(command -v $(PYTHON)) ($$($(PYTHON) --version))"; \
	  $(PYTHON) -m venv $(VENV) || { rm -rf $(VENV); exit 1; }; \
	fi
	$(VPY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $@

run: setup
	$(VPY) -m service.cli run  # the `neurotrack` command: .venv/bin/neurotrack run

test: setup test-tools lint typecheck unit vcan

# The unit's tests check it with systemd-analyze (security exposure, verify); as root the
# Debian package that has it is installed here, otherwise those tests skip and say why.
test-tools:
	@command -v systemd-analyze >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null \
	  && { echo "installing systemd (for systemd-analyze)"; export DEBIAN_FRONTEND=noninteractive; \
	       apt-get update -qq && apt-get install -y -qq --no-install-recommends systemd >/dev/null; }; } || true

lint: setup
	$(VPY) -m ruff check service drivers sim tests bench

typecheck: setup
	$(VPY) -m mypy

unit: setup
	$(VPY) -m pytest -m "not vcan"

# The vcan suite needs SocketCAN. tests/vcan/run.sh uses this kernel's vcan where it
# has one (creating vcan0 needs root, and it says so), and otherwise boots a Debian
# kernel under QEMU with virtme-ng and runs the suite there.
# (vng reopens its output, truncating a log file it was redirected to: pass it through cat)
vcan: setup
	@if ! NEUROTRACK_PYTHON='$(VPY)' bash tests/vcan/run.sh --host-check; then $(MAKE) --no-print-directory vm-setup; fi
	NEUROTRACK_PYTHON='$(VPY)' bash -o pipefail -c 'bash tests/vcan/run.sh 2>&1 | cat'

vm-setup:
	@if ! command -v qemu-system-x86_64 >/dev/null || ! command -v busybox >/dev/null \
	    || ! ls /boot/vmlinuz-* >/dev/null 2>&1; then \
	  if [ "$$(id -u)" != 0 ]; then echo "the vcan VM needs Debian packages: sudo apt-get install $(VM_DEBS)"; exit 1; fi; \
	  export DEBIAN_FRONTEND=noninteractive; apt-get update -qq && apt-get install -y -qq $(VM_DEBS) >/dev/null; fi
	@test -x $(VENV)/bin/vng || $(VPY) -m pip install --quiet --disable-pip-version-check -e '.[vcan]'

# Mutation testing of the tracking core (service/tracking/, every module in it): one mutant at
# a time, the core's tests with pytest -x; prints the score per module and the surviving
# mutants, and fails below 95 %. Not part of `make test` (it takes minutes); run it before a
# change to the core lands. `make mutation MODULES="metrics paths"` for some modules only.
mutation: setup
	$(VPY) tests/mutation/mutate.py --fail-under 95 $(MODULES)

bench: setup
	$(VPY) bench/bench_tracker.py
	$(VPY) bench/bench_recorder.py
	$(VPY) bench/bench_daemon.py
	$(VPY) bench/bench_small_board.py --in-vm  # the VM of make vcan (make vm-setup): about 5 minutes
	$(VPY) bench/bench_paths.py
	$(VPY) bench/bench_live.py
	$(VPY) bench/bench_review.py  # writes and reviews a 1 GB log: about 20 minutes

clean-venv:
	rm -rf $(VENV)
