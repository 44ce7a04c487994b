"""A robust image downloader: complete and checksummed, or absent.

Each file is streamed into a temporary ``.<image id>.<random>.part`` next to its destination, hashed
(sha256) while it arrives, decoded completely with PIL (a truncated JPEG or an HTML page served with status
200 is rejected and retried), and only then renamed into place. A JSON-lines ledger records each finished
file (sha256, bytes, pixel size); a rerun skips files whose bytes still match the ledger and fetches the rest,
so a killed run resumes where it stopped. Transient failures are retried by ``HttpClient``.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import tempfile
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from histscene.io import sha256_file
from histscene.sources.http import HttpClient, SourceError, TransientError

log = logging.getLogger(__name__)

# Pillow format name -> file extension and mime type of the stored file.
FORMATS: dict[str, tuple[str, str]] = {
    "JPEG": ("jpg", "image/jpeg"),
    "PNG": ("png", "image/png"),
    "TIFF": ("tif", "image/tiff"),
    "WEBP": ("webp", "image/webp"),
}
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(kw_only=True)
class DownloadOptions:
    workers: int = 4  # parallel downloads; the per-host rate limit, not this, bounds the load on a server
    max_bytes: int = 80_000_000  # refuse larger bodies (a 2048-px JPEG is ~1 MB; large TIFF scans ~50 MB)
    progress: bool = True  # tqdm bar with counts and MB


@dataclass
class DownloadTask:
    image_id: str  # already safe (see safe_id); the file is <dest_dir>/<image_id>.<ext from the bytes>
    url: str
    dest_dir: Path
    headers: dict[str, str] = field(default_factory=dict)
    expected_sha1: str | None = None  # when the source publishes one for exactly these bytes (Commons)


@dataclass
class DownloadResult:
    image_id: str
    url: str
    path: str | None = None  # absolute path of the stored file
    sha256: str | None = None
    size_bytes: int | None = None
    width: int | None = None
    height: int | None = None
    mime: str | None = None
    error: str | None = None  # set when the download failed for good
    resumed: bool = False  # True when the file was already complete on disk

    @property
    def ok(self) -> bool:
        return self.error is None


def safe_id(text: str) -> str:
    """A string safe as a file name: only [A-Za-z0-9._-], no leading dot, no path separators, <= 150 chars."""
    s = _SAFE.sub("_", str(text)).strip("._") or "x"
    if len(s) > 150:
        s = s[:130] + "_" + hashlib.sha1(s.encode()).hexdigest()[:12]
    return s


def verify_image(data: bytes) -> tuple[int, int, str]:
    """Decode ``data`` completely; return (width, height, Pillow format). ValueError if not a whole image."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt = im.format
            im.load()  # decodes every pixel: a truncated file fails here
            w, h = im.size
    except Exception as err:  # PIL raises OSError, SyntaxError, ValueError, DecompressionBombError...
        raise ValueError(f"not a complete image ({type(err).__name__}: {err})") from None
    if fmt not in FORMATS:
        raise ValueError(f"unsupported image format {fmt}")
    return w, h, fmt


class Ledger:
    """JSON lines, one per finished file; a torn last line (killed mid-write) is ignored."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self.entries: dict[str, dict] = {}
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    e = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(e, dict) and "image_id" in e:
                    self.entries[e["image_id"]] = e

    def add(self, result: DownloadResult, root: Path) -> None:
        e = asdict(result)
        e.pop("resumed")
        e["path"] = os.path.relpath(result.path, root) if result.path else None
        with self._lock:
            self.entries[result.image_id] = e
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(json.dumps(e, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())


def _existing(task: DownloadTask) -> Path | None:
    for ext, _ in FORMATS.values():
        p = task.dest_dir / f"{task.image_id}.{ext}"
        if p.exists():
            return p
    return None


def _resume(task: DownloadTask, ledger: Ledger, root: Path) -> DownloadResult | None:
    """The finished result if the file on disk is complete and matches the ledger, else None (and delete it)."""
    p = _existing(task)
    if p is None:
        return None
    e = ledger.entries.get(task.image_id)
    sha = sha256_file(p)
    if e is not None and e.get("sha256") == sha and e.get("url") == task.url:
        return DownloadResult(
            image_id=task.image_id,
            url=task.url,
            path=str(p),
            sha256=sha,
            size_bytes=p.stat().st_size,
            width=e.get("width"),
            height=e.get("height"),
            mime=e.get("mime"),
            resumed=True,
        )
    if e is None:
        # renamed into place (so verified) but killed before the ledger line: re-verify and adopt it
        try:
            w, h, fmt = verify_image(p.read_bytes())
        except ValueError:
            p.unlink()
            return None
        return DownloadResult(
            image_id=task.image_id,
            url=task.url,
            path=str(p),
            sha256=sha,
            size_bytes=p.stat().st_size,
            width=w,
            height=h,
            mime=FORMATS[fmt][1],
            resumed=True,
        )
    log.info("%s: file on disk differs from its recorded checksum (or its URL changed); fetching again", p.name)
    p.unlink()
    return None


def _fetch_one(task: DownloadTask, client: HttpClient, opts: DownloadOptions, stats: dict) -> DownloadResult:
    task.dest_dir.mkdir(parents=True, exist_ok=True)

    def receive(resp) -> DownloadResult:
        ctype = resp.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype and not ctype.startswith("image/") and ctype != "application/octet-stream":
            raise TransientError(f"not an image (Content-Type {ctype})")
        fd, tmp = tempfile.mkstemp(prefix=f".{task.image_id}.", suffix=".part", dir=task.dest_dir)
        tmp = Path(tmp)
        try:
            sha, sha1, n = hashlib.sha256(), hashlib.sha1(), 0
            buf = io.BytesIO()
            with os.fdopen(fd, "wb") as f:
                for chunk in resp.iter_content(1 << 16):  # a short body raises ChunkedEncodingError: retried
                    n += len(chunk)
                    if n > opts.max_bytes:
                        raise SourceError(f"{task.image_id}: larger than {opts.max_bytes} bytes")
                    sha.update(chunk)
                    sha1.update(chunk)
                    buf.write(chunk)
                    f.write(chunk)
                f.flush()
                os.fsync(f.fileno())
            if task.expected_sha1 and sha1.hexdigest() != task.expected_sha1.lower():
                raise TransientError("sha1 differs from the one the source publishes")
            try:
                w, h, fmt = verify_image(buf.getvalue())
            except ValueError as err:
                raise TransientError(str(err)) from None
            ext, mime = FORMATS[fmt]
            final = task.dest_dir / f"{task.image_id}.{ext}"
            os.replace(tmp, final)
            with stats["lock"]:
                stats["bytes"] += n
            return DownloadResult(
                image_id=task.image_id,
                url=task.url,
                path=str(final),
                sha256=sha.hexdigest(),
                size_bytes=n,
                width=w,
                height=h,
                mime=mime,
            )
        finally:
            if tmp.exists():
                tmp.unlink()

    try:
        return client.call(f"download {task.image_id}", task.url, receive, headers=task.headers or None)
    except SourceError as err:
        return DownloadResult(image_id=task.image_id, url=task.url, error=client.redact(str(err)))


def download_all(
    tasks: Sequence[DownloadTask],
    *,
    client: HttpClient,
    ledger_path: Path,
    root: Path,
    options: DownloadOptions | None = None,
    desc: str = "download",
) -> dict[str, DownloadResult]:
    """Download every task (skipping complete files); returns results keyed by image id.

    ``root`` is the scene folder: ledger paths are stored relative to it. Files of failed tasks are absent.
    """
    opts = options or DownloadOptions()
    ids = [t.image_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError("download_all: duplicate image ids in the task list")
    for t in tasks:  # temporaries left by a killed run
        if t.dest_dir.exists():
            for stale in t.dest_dir.glob(f".{t.image_id}.*.part"):
                stale.unlink()
    ledger = Ledger(ledger_path)
    results: dict[str, DownloadResult] = {}
    todo = []
    for t in tasks:
        r = _resume(t, ledger, root)
        if r is None:
            todo.append(t)
        else:
            results[t.image_id] = r
            if t.image_id not in ledger.entries:
                ledger.add(r, root)
    stats = {"bytes": 0, "lock": threading.Lock()}
    bar = tqdm(total=len(tasks), initial=len(results), desc=desc, unit="img", disable=not opts.progress)
    failed = 0
    try:
        with ThreadPoolExecutor(max_workers=max(1, opts.workers)) as pool:
            futures = [pool.submit(_fetch_one, t, client, opts, stats) for t in todo]
            for fut in as_completed(futures):
                r = fut.result()
                results[r.image_id] = r
                if r.ok:
                    ledger.add(r, root)
                else:
                    failed += 1
                bar.update(1)
                bar.set_postfix(failed=failed, MB=f"{stats['bytes'] / 1e6:.1f}")
    finally:
        bar.close()
    return {i: results[i] for i in ids}
