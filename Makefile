# What a course needs: `make demo` (the whole loop), `make test-fast` (after each edit: the maths, the planner, the
# prompts and the shapes, under a minute) and `make test` (the whole suite); the rest are studies.
PY := .venv/bin/python

.PHONY: demo test test-fast paper paper-pnp pnp-calibration sort hook sort-recipes hook-recipes stats bench clean

.venv/.installed: requirements.txt
	test -d .venv || python3 -m venv .venv
	$(PY) -m pip install -q -r requirements.txt
	touch .venv/.installed

demo: .venv/.installed
	$(PY) tools/experiments.py demo --workers 2

test: .venv/.installed
	$(PY) -m ruff format --check --quiet .
	$(PY) -m ruff check --quiet .
	$(PY) -m pytest -q -n 2 --dist loadfile tests

test-fast: .venv/.installed
	$(PY) -m pytest -q -m "not slow" tests

paper: .venv/.installed
	$(PY) tools/experiments.py paper --seeds 0,1,2 --workers 2

# Table 3 on the cluttered pick-and-place suite; its difficulty is set first, by full alone
pnp-calibration: .venv/.installed
	$(PY) tools/pnp_calibration.py run

paper-pnp: .venv/.installed
	$(PY) tools/pnp_study.py --workers 2

sort: .venv/.installed
	$(PY) tools/sort_study.py --workers 2

hook: .venv/.installed
	$(PY) tools/hook_study.py --workers 2

# each arm's recipe chosen on id from one grid (tools/recipes.py), then trained at fresh seeds
sort-recipes: .venv/.installed
	$(PY) tools/sort_study.py --recipes --workers 2

hook-recipes: .venv/.installed
	$(PY) tools/hook_study.py --recipes --workers 2

stats: .venv/.installed
	nice -n 10 $(PY) tools/stats.py

bench: .venv/.installed
	$(PY) tools/bench.py

clean:
	rm -rf runs
