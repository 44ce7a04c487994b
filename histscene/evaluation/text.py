"""Escaping of submitted text (method names, reasons) for each place it is shown, and strict JSON output.

A method name is free text from a submitter: it must not drive a terminal (control characters), break a
Markdown table (``|``) or a LaTeX document (``\\ { } $ & # ^ _ ~ %``). Summaries are strict JSON (RFC 8259:
no NaN or Infinity).
"""

from __future__ import annotations

import json
import os
import unicodedata
from pathlib import Path
from typing import Any

from histscene.layout import atomic_path

# LaTeX special characters -> text-mode replacements (docs/EVALUATION.md)
TEX_SPECIALS = {
    "\\": r"\textbackslash{}",
    "{": r"\{",
    "}": r"\}",
    "$": r"\$",
    "&": r"\&",
    "#": r"\#",
    "^": r"\textasciicircum{}",
    "_": r"\_",
    "~": r"\textasciitilde{}",
    "%": r"\%",
    "<": r"\textless{}",
    ">": r"\textgreater{}",
    "|": r"\textbar{}",
}


def _control(c: str) -> bool:
    return unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")  # C0/C1 controls, bidi and format marks


def terminal(s: str) -> str:
    """``s`` with every control or format character written as a visible escape (``\\x1b``, ``\\u202e``)."""
    return "".join(c.encode("unicode_escape").decode("ascii") if _control(c) else c for c in str(s))


def tex(s: str) -> str:
    """``s`` as LaTeX text: every special character escaped, control characters shown as escapes."""
    return "".join(TEX_SPECIALS.get(c, c) for c in terminal(s))


def markdown(s: str) -> str:
    """``s`` safe inside a Markdown table cell: ``|``, backslash and markup characters escaped."""
    out = terminal(s).replace("\\", "\\\\")
    for c in "|*_`[]<>#":
        out = out.replace(c, "\\" + c)
    return out


def dumps_strict(data: Any) -> str:
    """JSON text of ``data``; ValueError (naming nothing: the caller knows the file) on NaN or Infinity."""
    return json.dumps(data, indent=2, allow_nan=False, default=_default) + "\n"


def write_json_strict(path: str | os.PathLike, data: Any) -> None:
    """Write strict JSON atomically."""
    text = dumps_strict(data)
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(text)


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
