"""Shared machinery private to the package: config dataclasses, serialization (plain data, safe
torch files, atomic writes), the non-finite boundary guard and lazy package exports."""
