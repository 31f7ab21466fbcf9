"""Writing a benchmark's section into docs/benchmarks.md, between its markers."""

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
