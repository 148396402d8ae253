# The two commands of the README:
#   make example   set up .venv if needed, then run width and count on the shipped example row
#                  with the shipped detector and segmenter, and compare with the row's truth
#   make test      set up .venv if needed, then run the test suite
# Both install what is missing (the system library libusb-1.0 that open3d needs, Debian's venv
# module where it is left out, the Python packages) and reuse .venv afterwards; when pyproject.toml
# changes the packages are installed again into it (rm -rf .venv starts afresh).

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
STAMP  := $(VENV)/.installed
EXAMPLE := examples/sorghum_row
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: example test setup clean-example

setup: $(STAMP)

$(STAMP): pyproject.toml
	@ldconfig -p | grep -q 'libusb-1.0.so' || { echo "installing libusb-1.0-0 (needed by open3d)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq libusb-1.0-0 >/dev/null; }
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "phenocli needs Python 3.11, found " + sys.version.split()[0]'
	@$(VENV)/bin/python -m pip --version >/dev/null 2>&1 || $(PYTHON) -m venv --clear $(VENV) || { \
	  echo "installing python3.11-venv (Debian leaves venv's pip out of python3.11)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq python3.11-venv >/dev/null && \
	  $(PYTHON) -m venv --clear $(VENV); }
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

example: $(STAMP)
	$(VENV)/bin/phenocli width $(EXAMPLE) --out out/example-width --overlays
	$(VENV)/bin/phenocli count $(EXAMPLE) --out out/example-count
	$(VENV)/bin/phenocli evaluate out/example-width --truth $(EXAMPLE)/truth/coco.json --row $(EXAMPLE)/truth/row.csv
	@echo "reports: out/example-width/{stalks,frames,plots,traits}.csv, overlays in out/example-width/overlays/,"
	@echo "         figures against the truth in out/example-width/evaluation/"

test: $(STAMP)
	@$(VENV)/bin/python -m pytest; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure here" >&2; exit 1; fi; exit $$rc

clean-example:
	rm -rf out/example-width out/example-count
