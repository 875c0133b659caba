"""Text an input chose (file names, node names, messages quoting them) made safe to print.

Why one helper: the CLI's lines, the build log and validate's text report all print what a
hostile asset may hold (control characters, escape sequences, lone surrogates, bidirectional
overrides, file-name bytes that are not UTF-8). Escaped once, here, every one of them keeps a
terminal free of escape sequences, a log line on one line, and a UTF-8 stream encodable.
"""

from __future__ import annotations


def printable(text: str) -> str:
    """`text` safe for a terminal and a UTF-8 log: what is not printable (C0 and C1 controls,
    DEL, lone surrogates, bidirectional and other format characters) as a Python escape, the
    bytes of a non-UTF-8 file name (surrogate-escaped by the OS layer) as `\\xff`."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else _escape(c) for c in text)


def _escape(c: str) -> str:
    code = ord(c)
    if 0xDC80 <= code <= 0xDCFF:  # os.fsdecode's surrogateescape of one undecodable byte
        return f"\\x{code - 0xDC00:02x}"
    return ascii(c)[1:-1]
