# Two entry points, as the README's quickstart: `make demo` and `make test`.
# Each one sets up everything it needs first (system packages, a virtualenv).

VENV := .venv
PY := $(VENV)/bin/python
SYSTEM_PACKAGES := freedoom ffmpeg tshark libportaudio2 xvfb chocolate-doom nginx-light \
	opencv-doc espeak-ng sox alsa-utils nftables iproute2 nodejs

# The Khronos glTF-Validator (npm) that the export tests run, kept outside the repository.
NODE_TOOLS := $(HOME)/.cache/cuvr-node

.PHONY: demo test lint system-packages node-tools kernels

$(VENV)/.installed: pyproject.toml
	python3.11 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $@

system-packages:
	@missing=$$(for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
		echo "installing system packages: $$missing"; \
		apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; \
	fi

# npm comes with NodeSource's nodejs (this machine's), whose package conflicts with Debian's npm.
node-tools: system-packages
	@command -v npm >/dev/null || DEBIAN_FRONTEND=noninteractive apt-get install -y -q npm
	@test -d $(NODE_TOOLS)/node_modules/gltf-validator || \
		npm install --prefix $(NODE_TOOLS) --no-audit --no-fund -q gltf-validator

# numba compiles the client's kernels on first use (about a minute here) and caches them:
# doing it once at set-up keeps that minute out of the demo's tour and the tests' clocks.
# numba stamps a cached kernel with its own file only, but ours compile in kernels from other
# modules (segmentation composes difference's and median's, the renderer calls worlds'), so
# once any kernel source changes every cache goes: none may run code from the old source.
KERNEL_SOURCES := $(shell grep -rl --include='*.py' '@njit' client worlds protocol)

$(VENV)/.kernels: $(VENV)/.installed $(KERNEL_SOURCES)
	find client worlds protocol -path '*/__pycache__/*.nb[ic]' -delete
	$(PY) -m client.warmup
	touch $@

kernels: $(VENV)/.kernels

demo: system-packages kernels
	$(PY) -m tools.demo

test: system-packages node-tools kernels
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -n 2 -q

lint: $(VENV)/.installed
	$(PY) -m ruff check --fix .
	$(PY) -m ruff format .
