"""Test-strength tools: planted bugs (planted_bugs.py) and mutation testing (mutation.py); docs/testing.md."""
