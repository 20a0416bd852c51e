# The README's two quick-start commands are `make demo` and `make test`.
.PHONY: setup demo test test-slow lint profile

setup:
	./scripts/setup.sh

demo: setup
	.venv/bin/panotaichi demo

test: setup
	.venv/bin/python -m pytest -q

lint: setup
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

test-slow: setup
	PANOTAICHI_SLOW=1 .venv/bin/python -m pytest -q

profile: setup
	.venv/bin/python tools/profile.py
