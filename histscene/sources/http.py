"""HTTP for the remote sources: retries, per-host rate limits, secret redaction, credentials.

Every request made by the Mapillary, Europeana and Commons clients and by the downloader goes through
``HttpClient``. It retries 429 (honouring ``Retry-After``), 5xx, connection resets, timeouts and truncated
bodies with bounded, seeded exponential backoff; it spaces requests to one host by a minimum interval; and it
never lets a secret (token, API key) reach an exception message or a log line: secrets travel in headers, and
every message is passed through ``redact`` first.
"""

from __future__ import annotations

import email.utils
import logging
import os
import random
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import requests

from histscene import __version__
from histscene.errors import HistsceneError

log = logging.getLogger(__name__)

# A descriptive User-Agent, as the Wikimedia User-Agent policy asks of every client (name/version + contact).
DEFAULT_USER_AGENT = (
    f"histscene/{__version__} (dataset builder for historic-photo relocalisation; "
    "https://github.com/histscene/histscene) python-requests/" + requests.__version__
)

RETRY_STATUS = frozenset({429, 500, 502, 503, 504})  # transient by RFC 9110 / the APIs' own docs
SECRET_QUERY_KEYS = ("access_token", "wskey", "api_key", "apikey", "key", "token")


class SourceError(HistsceneError):
    """A remote source failed in a way the user must see; the message never contains a secret.

    A ValueError so that the command line prints it as a user-facing error (no traceback).
    """


class TransientError(SourceError):
    """A failure worth retrying (429, 5xx, reset, timeout, truncated or non-image body)."""

    def __init__(self, message: str, *, retry_after_s: float | None = None):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class MissingCredentialError(HistsceneError):
    """A source needs a key from the environment that is not set."""


@dataclass(kw_only=True)
class RetryPolicy:
    """How long to keep trying one request. Delays are in seconds."""

    max_retries: int = 8  # retries after the first try; 8 doublings of 0.5 s cover ~2 min of outage
    backoff_base_s: float = 0.5  # first backoff; doubled each retry (exponential backoff)
    backoff_max_s: float = 60.0  # cap of one backoff step
    jitter: float = 0.25  # +- fraction of each backoff, drawn from a seeded generator (no thundering herd)
    max_retry_after_s: float = 300.0  # a server's Retry-After is honoured up to this many seconds
    timeout_s: float = 30.0  # connect and read timeout per try
    seed: int = 0  # seed of the jitter generator (deterministic schedules)


@dataclass(kw_only=True)
class HttpConfig:
    """Client-wide settings shared by all sources of one run."""

    user_agent: str = DEFAULT_USER_AGENT
    requests_per_second: float = 4.0  # per host; well under every documented API limit
    retry: RetryPolicy = field(default_factory=RetryPolicy)


def redact(text: str, secrets: Iterable[str] = ()) -> str:
    """``text`` with every secret value and every secret-looking query parameter replaced by ``REDACTED``."""
    for s in secrets:
        if s:
            text = text.replace(s, "REDACTED")
    keys = "|".join(SECRET_QUERY_KEYS)
    return re.sub(rf"(?i)([?&](?:{keys})=)[^&\s'\"]+", r"\1REDACTED", text)


def retry_after_seconds(value: str | None, *, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delay-seconds or an HTTP-date); None if absent/bad."""
    if value is None:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    now = time.time() if now is None else now
    return max(0.0, when.timestamp() - now)


class RateLimiter:
    """At most ``rate`` request starts per second per host (a minimum interval, thread-safe)."""

    def __init__(self, rate: float):
        if rate <= 0:
            raise HistsceneError(f"requests_per_second must be positive, got {rate}")
        self.interval = 1.0 / rate
        self._next: dict[str, float] = {}
        self._lock = threading.Lock()

    def wait(self, host: str) -> None:
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next.get(host, now))
            self._next[host] = start + self.interval
        if start > now:
            time.sleep(start - now)


def env_credential(var: str, *, service: str, where_to_get: str) -> str:
    """The value of environment variable ``var``; a clear MissingCredentialError if unset or empty."""
    value = os.environ.get(var, "").strip()
    if not value:
        raise MissingCredentialError(
            f"{service} needs an API key in the environment variable {var}, which is not set. "
            f"Get one at {where_to_get} and run: export {var}=..."
        )
    return value


class HttpClient:
    """A retrying, rate-limited HTTP client (one ``requests.Session`` per thread)."""

    def __init__(self, config: HttpConfig | None = None, *, secrets: Iterable[str] = (), sleep=time.sleep):
        self.config = config or HttpConfig()
        self.secrets = [s for s in secrets if s]
        self.limiter = RateLimiter(self.config.requests_per_second)
        self._local = threading.local()
        self._rng = random.Random(self.config.retry.seed)
        self._rng_lock = threading.Lock()
        self._sleep = sleep
        self.retries = 0  # total retries made (for reports and tests)
        self._count_lock = threading.Lock()

    def add_secret(self, secret: str) -> None:
        if secret:
            self.secrets.append(secret)

    def redact(self, text: str) -> str:
        return redact(str(text), self.secrets)

    @property
    def session(self) -> requests.Session:
        s = getattr(self._local, "session", None)
        if s is None:
            s = requests.Session()
            s.headers["User-Agent"] = self.config.user_agent
            self._local.session = s
        return s

    def backoff_s(self, attempt: int, retry_after_s: float | None = None) -> float:
        """Delay before retry number ``attempt`` (0-based): Retry-After if given, else jittered doubling."""
        p = self.config.retry
        if retry_after_s is not None:
            return min(retry_after_s, p.max_retry_after_s)
        base = min(p.backoff_max_s, p.backoff_base_s * (2.0**attempt))
        with self._rng_lock:
            u = self._rng.uniform(-p.jitter, p.jitter)
        return max(0.0, base * (1.0 + u))

    def call(self, what: str, url: str, fn: Callable[[requests.Response], Any], **kwargs) -> Any:
        """GET ``url`` and return ``fn(response)``, retrying transient failures; ``what`` names the request.

        ``fn`` runs inside the retry loop, so a body that turns out truncated or malformed can raise
        ``TransientError`` to be retried. Non-retryable HTTP statuses raise SourceError (redacted).
        """
        p = self.config.retry
        host = urlsplit(url).netloc
        last = "no attempt"
        for attempt in range(p.max_retries + 1):
            self.limiter.wait(host)
            retry_after = None
            try:
                # requests drops Authorization on a cross-host redirect but not other headers (X-Api-Key):
                # a request carrying a secret follows no redirect at all
                secret = any(
                    v and any(s in str(v) for s in self.secrets) for v in (kwargs.get("headers") or {}).values()
                )
                with self.session.get(
                    url, timeout=p.timeout_s, stream=True, allow_redirects=not secret, **kwargs
                ) as resp:
                    if secret and resp.is_redirect:
                        raise SourceError(
                            self.redact(f"{what}: {_short(url)} redirects elsewhere; not following with the key")
                        )
                    if resp.status_code in RETRY_STATUS:
                        retry_after = retry_after_seconds(resp.headers.get("Retry-After"))
                        raise TransientError(f"HTTP {resp.status_code}", retry_after_s=retry_after)
                    if resp.status_code >= 400:
                        raise SourceError(
                            self.redact(f"{what}: HTTP {resp.status_code} from {_short(url)}: {_snippet(resp)}")
                        )
                    return fn(resp)
            except TransientError as err:
                last = str(err)
                retry_after = err.retry_after_s
            except (requests.ConnectionError, requests.Timeout, requests.exceptions.ChunkedEncodingError) as err:
                last = type(err).__name__
            except requests.RequestException as err:  # invalid URL and the like: not worth retrying
                raise SourceError(self.redact(f"{what}: request to {_short(url)} failed: {err}")) from None
            if attempt == p.max_retries:
                break
            with self._count_lock:
                self.retries += 1
            delay = self.backoff_s(attempt, retry_after)
            log.debug("%s: %s, retry %d in %.3f s", what, self.redact(last), attempt + 1, delay)
            self._sleep(delay)
        raise SourceError(
            self.redact(f"{what}: gave up on {_short(url)} after {p.max_retries + 1} tries (last: {last})")
        )

    def get_json(self, what: str, url: str, *, params: Mapping | None = None, headers=None) -> Any:
        """GET and decode JSON. A body that is not JSON is a SourceError naming the request."""

        def parse(resp: requests.Response):
            body = resp.content  # raises ChunkedEncodingError on a truncated body -> retried
            try:
                return resp.json() if body else None
            except ValueError:
                ctype = resp.headers.get("Content-Type", "?")
                if "json" not in ctype:  # an HTML error page or proxy page: transient more often than not
                    raise TransientError(f"not JSON (Content-Type {ctype})") from None
                raise SourceError(self.redact(f"{what}: malformed JSON from {_short(url)}: {body[:120]!r}")) from None

        return self.call(what, url, parse, params=params, headers=headers)


def _short(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}{parts.path}"


def _snippet(resp: requests.Response) -> str:
    try:
        return resp.text[:200].replace("\n", " ")
    except Exception:  # noqa: BLE001 - only for an error message
        return "?"
