"""Text from a user's file, made safe to print on a terminal in a one-line message.

A config key, a value or a file name can hold bytes a terminal obeys: ``\\x1b[2J`` clears
the screen, a carriage return overwrites the line, U+202E (RIGHT-TO-LEFT OVERRIDE) makes
text read backwards (the "Trojan Source" attack, CVE-2021-42574). :func:`printable`
shows each such character as a visible escape instead, as Python's ``repr`` would.
"""

from __future__ import annotations

_NAMED = {"\t": "\\t", "\n": "\\n", "\r": "\\r"}


def _escape(code: int) -> str:
    char = chr(code)
    if char in _NAMED:
        return _NAMED[char]
    return f"\\x{code:02x}" if code <= 0xFF else f"\\u{code:04x}"


_UNSAFE = [
    *range(0x00, 0x20),  # C0 controls, tab and line feed too: a message is one line
    0x7F,  # DEL
    *range(0x80, 0xA0),  # C1 controls (0x9b is a one-byte CSI on some terminals)
    0x2028,  # LINE SEPARATOR and PARAGRAPH SEPARATOR: str.splitlines() breaks at them
    0x2029,
    *range(0x202A, 0x202F),  # bidi embeddings and overrides (LRE, RLE, PDF, LRO, RLO)
    *range(0x2066, 0x206A),  # bidi isolates (LRI, RLI, FSI, PDI)
    # Lone surrogates: a file name that is not UTF-8 arrives as "\udcff" (Python's
    # surrogateescape) and would make the write to a UTF-8 terminal fail.
    *range(0xD800, 0xE000),
]
_TABLE = {code: _escape(code) for code in _UNSAFE}


def printable(text: str) -> str:
    """``text`` with every control character, bidi control and lone surrogate written
    as an escape (``\\x1b``, ``\\n``, ``\\u202e``); everything else, backslashes
    included, is left as it is."""
    return text.translate(_TABLE)
