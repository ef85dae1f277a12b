# dlolab: `make run` starts everything, `make test` runs every test. Both install what is missing.
.PHONY: run test bench bootstrap services lint train-corrector train-dynamics

bootstrap:
	@bash scripts/bootstrap.sh

run: bootstrap
	@.venv/bin/python -m backend.cli run

services:
	@bash scripts/services.sh

test: bootstrap services
	@.venv/bin/python -m pytest -p no:cacheprovider tests

bench: bootstrap
	@.venv/bin/python -m bench

# ruff (style, complexity, argument counts), the formatter's check, mypy on backend and models.
lint: bootstrap
	@.venv/bin/python -m ruff check backend workers models bench examples tests
	@.venv/bin/python -m ruff format --check backend workers models bench examples tests
	@.venv/bin/python -m mypy backend models
