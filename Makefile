# GVX top-level Makefile. The two commands a newcomer needs:
#   make run    generate a sample, pre-filter it, render it (CPU or GPU as found), print a summary
#   make test   install what is missing, build, run every CPU test (ctest + pytest)
# Everything installs itself: Debian packages (apt-get, through sudo when not root) and a Python
# venv in .venv.

SHELL := /bin/bash
BUILD ?= build
VENV ?= .venv
PY := $(VENV)/bin/python
JOBS ?= $(shell nproc)
DATA ?= data
APT_PACKAGES := cmake ninja-build g++ pkg-config libzstd-dev liblz4-dev nlohmann-json3-dev \
  libgtest-dev libvtk9-dev libvtk-dicom-dev libopenvdb-dev libtbb-dev libgrpc++-dev \
  protobuf-compiler-grpc libprotobuf-dev protobuf-compiler libturbojpeg0-dev xvfb \
  fonts-dejavu-core libpng-dev
# Containers (tests/test_containers.py, docker/): podman with runc, CNI DNS, a base image by debootstrap.
APT_PACKAGES += podman podman-compose runc debootstrap golang-github-containernetworking-plugin-dnsname
CMAKE_FLAGS ?=
# make test runs every test it has or fails: a tool not built, a missing container runtime or a
# missing GoogleTest is an error, not a skip (GVX_STRICT_TESTS=0 lets them skip, e.g. on a laptop
# without podman).
GVX_STRICT_TESTS ?= 1

.PHONY: all deps apt venv build test test-cpp test-py run bench-prefilter format clean

all: build

# Debian packages: installed only when some are missing (needs root, as on CI).
deps: apt venv

apt:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi

$(VENV)/.stamp: requirements.txt
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q -e client
	@touch $@

venv: $(VENV)/.stamp

$(BUILD)/build.ninja: CMakeLists.txt
	cmake -S . -B $(BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Release -DGVX_REQUIRE_GTEST=$(GVX_STRICT_TESTS) $(CMAKE_FLAGS)

build: apt $(BUILD)/build.ninja
	cmake --build $(BUILD) -j $(JOBS)

test-cpp: build
	cd $(BUILD) && ctest --output-on-failure -j $(JOBS)

test-py: build venv
	GVX_BUILD=$(abspath $(BUILD)) GVX_REQUIRE_TOOLS=$(GVX_STRICT_TESTS) \
	  GVX_REQUIRE_CONTAINERS=$(GVX_STRICT_TESTS) $(PY) -m pytest -q -rs tests

test: test-cpp test-py

run: build venv
	GVX_BUILD=$(abspath $(BUILD)) DATA=$(DATA) bash tests/run_demo.sh

bench-prefilter: build venv
	GVX_BUILD=$(abspath $(BUILD)) $(PY) bench/prefilter.py

format:
	find brickstore server client bench -name '*.h' -o -name '*.cc' -o -name '*.cu' -o -name '*.cuh' | xargs clang-format -i

clean:
	rm -rf $(BUILD)

.PHONY: bench-render
bench-render: build venv
	GVX_BUILD=$(abspath $(BUILD)) $(PY) bench/render_service_bench.py

# Container images of the brick store and the CPU render node (podman; see docker/README.md).
.PHONY: docker
docker: build
	bash docker/build_images.sh $(abspath $(BUILD))
