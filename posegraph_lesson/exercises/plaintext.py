"""Text a student's notebook controls, made safe to show: no control characters, no escape sequences, one line.

Used for everything the grader writes that a submission can influence: error messages and names in
the feedback, submission names in the CSV and in file names.
"""

from __future__ import annotations

import unicodedata

_INVISIBLE = ("Cc", "Cf", "Cs", "Co", "Zl", "Zp")


def readable(text: str) -> str:
    """``text`` with undecodable bytes (surrogate escapes), control and format characters made visible.

    ``\\xe9`` for a byte that was not UTF-8, ``\\n`` / ``\\t`` / ``\\x1b`` / ``\\u202e`` for a control or
    bidirectional-format character, ``\\\\`` for a backslash; everything else is kept.
    """
    out = []
    for ch in text:
        o = ord(ch)
        if 0xDC80 <= o <= 0xDCFF:  # os.fsdecode's surrogateescape of an undecodable byte
            out.append(f"\\x{o - 0xDC00:02x}")
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\n\t\r":
            out.append({"\n": "\\n", "\t": "\\t", "\r": "\\r"}[ch])
        elif unicodedata.category(ch) in _INVISIBLE:
            out.append(f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}")
        else:
            out.append(ch)
    return "".join(out)


def visible(text: str) -> str:
    """:func:`readable`, but backslashes kept as they are (for feedback lines, where no name is rebuilt)."""
    return readable(text).replace("\\\\", "\\")


def quote(text: object, limit: int = 300) -> str:
    """Student-controlled text for inside one feedback line: visible, at most ``limit`` characters."""
    s = visible(str(text))
    return s if len(s) <= limit else s[:limit] + "..."
