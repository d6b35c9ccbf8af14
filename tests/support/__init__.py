"""Helpers the test modules share (plain functions and data; the shared fixtures are in tests/conftest.py).

tests/ is on sys.path (pytest puts a rootdir conftest's folder there), so a test imports them as
`from support.cli import run_cli`.
"""
