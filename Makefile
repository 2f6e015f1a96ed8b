# Two commands a course needs: `make demo` (the whole loop) and `make test` (the test suite).
PY := .venv/bin/python

.PHONY: demo test paper clean

.venv/.installed: requirements.txt
	test -d .venv || python3 -m venv .venv
	$(PY) -m pip install -q -r requirements.txt
	touch .venv/.installed

demo: .venv/.installed
	$(PY) tools/experiments.py demo

test: .venv/.installed
	$(PY) -m pytest -q tests

clean:
	rm -rf runs

paper: .venv/.installed
	$(PY) tools/experiments.py paper --seeds 0,1,2 --workers 2
