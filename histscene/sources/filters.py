"""Filters for remote images: licences, dates, mime types, resolution, duplicates (exact and perceptual).

Licences arrive as free text ("CC-BY-SA-3.0-de", "Public domain", "pd-old") or as rights URLs
(``http://creativecommons.org/licenses/by/4.0/``, ``http://rightsstatements.org/vocab/NoC-NC/1.0/``).
``normalise_licence`` maps both onto a family (``public-domain``, ``cc0``, ``cc-by``, ``cc-by-sa``, ...) and a
short display name; the allow-list is a list of families.
"""

from __future__ import annotations

import html
import re
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

# Families the paper's dataset may redistribute with attribution (docs/SOURCES.md "Licences").
DEFAULT_LICENCES = ["public-domain", "cc0", "cc-by", "cc-by-sa"]
DEFAULT_MIME_TYPES = ["image/jpeg", "image/png", "image/tiff"]  # what PIL and COLMAP both read


@dataclass(kw_only=True)
class FilterOptions:
    """Filters shared by every remote source (each source's options may override them)."""

    licences: list[str] = field(default_factory=lambda: list(DEFAULT_LICENCES))  # allowed licence families
    mime_types: list[str] = field(default_factory=lambda: list(DEFAULT_MIME_TYPES))
    min_side_px: int = 480  # shorter side; smaller scans carry too little detail for SIFT registration
    keep_unknown_year: bool = False  # a historic image without any date cannot be shown to be historic
    near_duplicate_bits: int = 6  # dHash Hamming distance (of 64 bits) at or below which two are one photo


@dataclass(frozen=True)
class Licence:
    family: str  # e.g. cc-by-sa, public-domain, rs-noc-nc, unknown
    name: str  # short display name, e.g. "CC BY-SA 4.0"
    url: str | None  # canonical deed URL when known


_CC_NAMES = {
    "by": "CC BY",
    "by-sa": "CC BY-SA",
    "by-nd": "CC BY-ND",
    "by-nc": "CC BY-NC",
    "by-nc-sa": "CC BY-NC-SA",
    "by-nc-nd": "CC BY-NC-ND",
}


def normalise_licence(text: str | None) -> Licence:
    """Map a licence string or rights URL onto a ``Licence``; family ``unknown`` when not recognised."""
    if not text:
        return Licence("unknown", "unknown", None)
    raw = html.unescape(re.sub(r"<[^>]+>", "", str(text))).strip()
    s = raw.lower().strip()
    m = re.search(r"creativecommons\.org/licenses/([a-z-]+)/(\d\.\d)", s)
    if m and m.group(1) in _CC_NAMES:
        kind, ver = m.group(1), m.group(2)
        return Licence(f"cc-{kind}", f"{_CC_NAMES[kind]} {ver}", f"https://creativecommons.org/licenses/{kind}/{ver}/")
    if re.search(r"creativecommons\.org/publicdomain/zero", s):
        return Licence("cc0", "CC0 1.0", "https://creativecommons.org/publicdomain/zero/1.0/")
    if re.search(r"creativecommons\.org/publicdomain/mark", s):
        return Licence("public-domain", "Public domain", "https://creativecommons.org/publicdomain/mark/1.0/")
    m = re.search(r"rightsstatements\.org/vocab/([a-z-]+)/", s)
    if m:
        code = m.group(1).upper().replace("NOC", "NoC").replace("INC", "InC")
        return Licence(f"rs-{m.group(1)}", f"RightsStatements {code}", raw)
    flat = re.sub(r"[\s_]+", " ", s)
    if re.fullmatch(r"(cc[ -]?0|cc[ -]zero|cc0 1\.0( universal)?( \(cc0 1\.0\))?)", flat):
        return Licence("cc0", "CC0 1.0", "https://creativecommons.org/publicdomain/zero/1.0/")
    if re.match(r"(public ?domain|pd\b|pd-|no restrictions|no known copyright)", flat):
        return Licence("public-domain", "Public domain", None)
    m = re.fullmatch(r"cc[ -](by(?:[ -](?:sa|nd|nc))*)(?:[ -](\d\.\d))?(?:[ -]([a-z]{2}))?", flat)
    if m:
        kind = m.group(1).replace(" ", "-")
        if kind in _CC_NAMES:
            ver = m.group(2)
            name = _CC_NAMES[kind] + (f" {ver}" if ver else "")
            url = f"https://creativecommons.org/licenses/{kind}/{ver}/" if ver else None
            return Licence(f"cc-{kind}", name, url)
    return Licence("unknown", raw[:80], None)


def licence_allowed(lic: Licence, allowed: Iterable[str]) -> bool:
    return lic.family in set(allowed)


_YEAR = re.compile(r"(?<!\d)(1[0-9]{3}|20[0-9]{2})(?!\d)")


def parse_year(value) -> int | None:
    """The latest plausible year (1000-2099) in a date string or list of them; None if none.

    The latest, because "historic before Y" must hold for a range such as "1890-1910" as a whole.
    """
    if value is None:
        return None
    if isinstance(value, list | tuple):
        years = [y for y in (parse_year(v) for v in value) if y is not None]
        return max(years) if years else None
    if isinstance(value, int | np.integer):
        return int(value) if 1000 <= int(value) <= 2099 else None
    text = re.sub(r"<[^>]+>", " ", str(value))
    years = [int(y) for y in _YEAR.findall(text)]
    return max(years) if years else None


def strip_html(value: str | None) -> str | None:
    """Plain text from an HTML fragment (Commons extmetadata values are HTML)."""
    if value is None:
        return None
    text = html.unescape(re.sub(r"<[^>]+>", "", str(value)))
    return re.sub(r"\s+", " ", text).strip() or None


# --------------------------------------------------------------------------- perceptual hash


def dhash(image, hash_size: int = 8) -> int:
    """Difference hash: 64 bits (for hash_size 8) comparing horizontally adjacent pixels of a grey thumbnail.

    ``image``: a PIL image (any mode). Robust to rescaling and recompression; not to crops or rotations.
    """
    from PIL import Image

    grey = image.convert("L").resize((hash_size + 1, hash_size), Image.Resampling.LANCZOS)
    a = np.asarray(grey, dtype=np.int16)  # (hash_size, hash_size + 1)
    bits = (a[:, 1:] > a[:, :-1]).ravel()
    return int(sum(1 << i for i, b in enumerate(bits) if b))


def hamming(a: int, b: int) -> int:
    return (a ^ b).bit_count()


def near_duplicate_groups(hashes: dict[str, int], max_bits: int) -> dict[str, str]:
    """For each id whose hash lies within ``max_bits`` of an earlier id (in sorted id order): that id.

    Returns ``{duplicate_id: kept_id}``; ids not in the result are kept.
    """
    kept: list[tuple[str, int]] = []
    dup: dict[str, str] = {}
    for iid in sorted(hashes):
        h = hashes[iid]
        match = next((k for k, kh in kept if hamming(h, kh) <= max_bits), None)
        if match is None:
            kept.append((iid, h))
        else:
            dup[iid] = match
    return dup
