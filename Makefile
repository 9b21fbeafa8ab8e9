# Two commands do everything: `make demo` and `make test` (each sets up first).
PY := .venv/bin/python
OUT ?= outputs/demo

.PHONY: setup demo lint test quick bench clean
setup:
	@scripts/setup.sh

demo: setup
	$(PY) apps/demo.py --out $(OUT)

lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

test: lint
	$(PY) -m pytest tests

# the quick loop: every test but the slow ones (fits, trainings, whole programs), two at a time
quick: lint
	$(PY) -m pytest tests -m "not slow" -n 2

bench: setup
	PERFCEPTION_EXTRAS=test,ray,bench scripts/setup.sh
	for b in bench/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf outputs .venv
