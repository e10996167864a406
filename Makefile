# The two commands of the README: `make render` and `make test`. Both set everything up first.
PY := .venv/bin/python
SCENE ?= scenes/lighthouse.xml
OUT ?= out

.PHONY: setup render test bench clean
setup:
	@bash scripts/setup.sh

render: setup
	$(PY) -m mitsuba_airlight compare $(SCENE) --spp 4 --seconds 20 -o $(OUT)/lighthouse --force

test: setup
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15 tests

bench: setup
	$(PY) -m mitsuba_airlight bench

clean:
	rm -rf $(OUT) .pytest_cache
