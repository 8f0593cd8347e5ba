# README command 1: `make demo`; command 2: `make test`. Both set everything up first.
.PHONY: setup demo test lint bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	@bash -c 'source scripts/ros_env.sh && .venv/bin/python -m ccnext_ros.demo'

test: setup
	@bash scripts/test.sh

lint: setup
	@.venv/bin/ruff check .

bench: setup
	@bash -c 'source scripts/ros_env.sh && .venv/bin/ccnext-bench model'

clean:
	rm -rf build install log out .pytest_cache
