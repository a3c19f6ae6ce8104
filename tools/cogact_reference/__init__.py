"""Reference modules of tools/make_cogact_fixture.py (see the docstrings of each file)."""
