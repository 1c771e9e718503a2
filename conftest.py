"""Root conftest: makes the source tree importable for pytest without installing it."""
