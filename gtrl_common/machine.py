"""The CPU by name, for result files and reports ("AMD EPYC (Zen 4)", not "x86_64").

Reads Linux's /proc/cpuinfo (model name, vendor, family, model); elsewhere it falls back to
platform.processor(). AMD's family and model numbers name the core generation, which a
virtual machine's bare "AMD EPYC" model name leaves out.
"""
from __future__ import annotations

import pathlib
import platform

# AMD family 0x19 model ranges (AMD's revision guides): Zen 3 or Zen 4; family 0x1A is Zen 5.
_AMD_19 = [(0x00, 0x0F, "Zen 3"), (0x10, 0x1F, "Zen 4"), (0x20, 0x5F, "Zen 3"),
           (0x60, 0x7F, "Zen 4"), (0xA0, 0xAF, "Zen 4")]


def _cpuinfo(text: str) -> dict[str, str]:
    """The first processor's `key: value` fields of a /proc/cpuinfo text."""
    fields = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name with AMD's core generation when its numbers give it, e.g.
    "AMD EPYC (Zen 4)"; platform.processor() (or the architecture) where /proc/cpuinfo is not
    readable. `cpuinfo`: a /proc/cpuinfo text (tests), else this machine's."""
    if cpuinfo is None:
        try:
            cpuinfo = pathlib.Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    f = _cpuinfo(cpuinfo)
    name = " ".join(f.get("model name", "").split())
    if not name:
        return platform.processor() or platform.machine() or "unknown CPU"
    generation = None
    if f.get("vendor_id") == "AuthenticAMD":
        try:
            family, model = int(f.get("cpu family", "")), int(f.get("model", ""))
        except ValueError:
            family = model = -1
        if family == 0x1A:
            generation = "Zen 5"
        elif family == 0x19:
            generation = next((g for lo, hi, g in _AMD_19 if lo <= model <= hi), None)
    if generation and "zen" not in name.lower():
        name = f"{name} ({generation})"
    return name
