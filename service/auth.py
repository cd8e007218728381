"""Who may call: optional API keys (HTTP bearer header, gRPC ``authorization`` metadata) and TLS.

Keys come from ``api_keys`` (``NHUMAN_API_KEYS``: separated by commas or whitespace) and
``api_keys_file`` (``NHUMAN_API_KEYS_FILE``: one key per line; blank lines and lines
starting with ``#`` are ignored), both together. With no key configured, everyone may call.
With keys, prediction and model routes need ``Authorization: Bearer <key>`` (HTTP) or the
metadata ``authorization: Bearer <key>`` (gRPC); the probes (``/healthz``, ``/readyz``, gRPC
health), ``/metrics``, the API description (``/docs``, ``/openapi.json``, gRPC reflection)
stay open: probes and scrapers carry no keys, and the API description is public anyway.

A presented key is compared with every configured key, all of them every time, through the
sha256 of each (`hmac.compare_digest` of equal-length digests): the time taken says neither
which key nor how long. Keys are never logged; errors about the key file name its line.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import ssl
from collections.abc import Iterable
from pathlib import Path

from service.settings import Settings

_KEY = re.compile(r"[\x21-\x7e]+")  # printable ASCII, no spaces (an HTTP header value token)
_BEARER = re.compile(r"\s*bearer\s+(\S+)\s*", re.IGNORECASE)
CHALLENGE = 'Bearer realm="nhuman"'
MISSING = "missing API key: send the header 'Authorization: Bearer <key>'"
INVALID = "invalid API key"


class ConfigError(ValueError):
    """A setting names a file that cannot be used (keys, certificates): the server does not start."""


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


class ApiKeys:
    """The configured keys, kept only as sha256 digests."""

    def __init__(self, keys: Iterable[str]) -> None:
        self._digests = [_digest(k) for k in dict.fromkeys(keys)]
        if not self._digests:
            raise ConfigError("no API keys")

    def __len__(self) -> int:
        return len(self._digests)

    def __repr__(self) -> str:
        return f"ApiKeys({len(self)} keys)"

    def matches(self, key: str) -> bool:
        """Constant time over all keys: every digest is compared, whatever matched first."""
        presented = _digest(key)
        found = False
        for digest in self._digests:
            found |= hmac.compare_digest(presented, digest)
        return found

    def check(self, authorization: str | None) -> str | None:
        """None if the ``Authorization`` value carries a valid key; otherwise why not (for the client)."""
        if not authorization:
            return MISSING
        match = _BEARER.fullmatch(authorization)
        if match is None:
            return MISSING
        return None if self.matches(match.group(1)) else INVALID


def parse_keys_file(path: Path) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"NHUMAN_API_KEYS_FILE {str(path)!r} cannot be read: {type(exc).__name__}") from None
    keys = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if not _KEY.fullmatch(line):
            raise ConfigError(
                f"NHUMAN_API_KEYS_FILE {str(path)!r} line {number}: a key is printable ASCII without spaces"
            )
        keys.append(line)
    return keys


def api_keys(settings: Settings) -> ApiKeys | None:
    """The keys the settings configure, or None (no authentication)."""
    keys: list[str] = []
    if settings.api_keys is not None:
        for key in re.split(r"[\s,]+", settings.api_keys.get_secret_value()):
            if not key:
                continue
            if not _KEY.fullmatch(key):
                raise ConfigError("NHUMAN_API_KEYS: a key is printable ASCII without spaces or commas")
            keys.append(key)
    if settings.api_keys_file is not None:
        keys += parse_keys_file(settings.api_keys_file)
        if not keys:
            raise ConfigError(f"NHUMAN_API_KEYS_FILE {str(settings.api_keys_file)!r} holds no key")
    if not keys:
        if settings.api_keys is not None and settings.api_keys.get_secret_value().strip():
            raise ConfigError("NHUMAN_API_KEYS holds no key")
        return None
    return ApiKeys(keys)


def tls_files(settings: Settings) -> tuple[bytes, bytes] | None:
    """(certificate chain PEM, private key PEM) when TLS is configured, checked to form a pair."""
    if settings.tls_cert_file is None:
        return None
    assert settings.tls_key_file is not None  # the settings require both or neither
    try:
        cert, key = settings.tls_cert_file.read_bytes(), settings.tls_key_file.read_bytes()
    except OSError as exc:
        raise ConfigError(f"TLS: {exc.filename!r} cannot be read: {exc.strerror}") from None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        context.load_cert_chain(settings.tls_cert_file, settings.tls_key_file)
    except ssl.SSLError as exc:
        raise ConfigError(
            f"TLS: NHUMAN_TLS_CERT_FILE and NHUMAN_TLS_KEY_FILE are not a PEM certificate and its key ({exc.reason})"
        ) from None
    return cert, key
