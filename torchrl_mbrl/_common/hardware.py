"""What CPU this is: its model name and flags, for timing records and precision choices."""

from __future__ import annotations

import platform
import subprocess

__all__ = ["cpu_flags", "cpu_model", "describe_flags"]


def cpu_model() -> str:
    """``lscpu``'s model name (else ``platform.processor()``, else ``"unknown CPU"``)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        out = ""
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "Model name":
            return value.strip()
    return platform.processor() or "unknown CPU"


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The CPU's flags (``/proc/cpuinfo``'s ``flags`` lines; empty where it cannot be read).

    Args:
        cpuinfo (str, optional): the text to read instead of ``/proc/cpuinfo``.

    Examples:
        >>> sorted(cpu_flags("processor : 0\\nflags : fpu avx2 fma\\n"))
        ['avx2', 'fma', 'fpu']
    """
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return frozenset()
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            flags.update(value.split())
    return frozenset(flags)


def describe_flags(prefixes: tuple[str, ...], flags: frozenset[str] | None = None) -> str:
    """The flags starting with one of ``prefixes``, sorted and space-separated, or
    ``"none of <prefixes>"`` (e.g. ``("avx2", "avx512", "amx")`` for a timing record).

    Examples:
        >>> describe_flags(("avx512", "amx"), frozenset({"avx2", "fma"}))
        'none of avx512/amx'
    """
    flags = cpu_flags() if flags is None else flags
    keep = sorted(f for f in flags if f.startswith(prefixes))
    return " ".join(keep) or "none of " + "/".join(prefixes)
