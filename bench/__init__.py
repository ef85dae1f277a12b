"""`make bench`: one module per area; `python -m bench` runs them (see bench/__main__.py)."""
