"""Writing a benchmark's section into docs/benchmarks.md, between its
markers, and naming the host it ran on."""

import os
import platform
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def write_section(begin, end, body):
    """Replace the text between the markers ``begin`` and ``end`` with
    ``body`` (lines), or append the section if the markers are missing."""
    section = "\n".join([begin, *body, end])
    text = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    if begin in text:
        head, rest = text.split(begin, 1)
        text = head + section + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    DOC.write_text(text)


def host():
    """The CPU the figures were measured on, e.g. "AMD EPYC (family 26,
    model 2, avx512f), 2 CPUs": the same code's speed differs by 2-3x between
    hosts (docs/limitations.md), so every run names its own."""
    try:
        info = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        info = ""
    fields = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in info.splitlines() if ":" in line)}
    name = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields:
        flags = fields.get("flags", "").split()
        vector = next((f for f in ("avx512f", "avx2") if f in flags), "no avx2")
        name += f" (family {fields['cpu family']}, model {fields.get('model', '?')}, {vector})"
    return f"{name}, {os.cpu_count()} CPUs"
