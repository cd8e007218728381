"""The model file is checked against its expected sha256 before it is loaded.

The expected digest comes from, in this order:

1. the setting ``model_sha256`` (``NHUMAN_MODEL_SHA256``), when given;
2. the model card next to the file (``pedestrians.pt`` -> ``pedestrians.md``), whose
   ``| sha256 | `<64 hex digits>` |`` row `model/artifacts/` cards carry.

A file whose digest differs (truncated, corrupt, tampered with, or simply another file)
is refused: the service never reports ready and says why. A file with neither (a
researcher's own export) loads unverified, with a warning in the log, unless
``model_require_sha256`` is set, in which case it is refused too.

The file is read once here and once by the loader; whoever can rewrite it between the
two can also rewrite the card or the setting, so the check guards against accidents and
tampering in transit or at rest, not against a writer on the same host at that instant.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

_CARD_ROW = re.compile(r"^\|\s*sha256\s*\|\s*`?([^`|\s]*)`?\s*\|", re.MULTILINE | re.IGNORECASE)
_HEX64 = re.compile(r"[0-9a-f]{64}")


class IntegrityError(ValueError):
    """The model file is missing, does not match its expected sha256, or cannot be verified."""


@dataclass(frozen=True)
class Verification:
    digest: str  # sha256 of the file, hex
    source: str | None  # where the expected digest came from; None: nothing to check against


def file_sha256(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def card_path(model: Path) -> Path:
    return model.with_suffix(".md")


def card_sha256(card: Path) -> str | None:
    """The digest a model card states; None if the card has no sha256 row."""
    match = _CARD_ROW.search(card.read_text(encoding="utf-8", errors="replace"))
    if match is None:
        return None
    value = match.group(1).lower()
    if not _HEX64.fullmatch(value):
        raise IntegrityError(f"model card {str(card)!r}: its sha256 row is not 64 hex digits")
    return value


def expected_sha256(model: Path, configured: str | None) -> tuple[str | None, str | None]:
    """(expected digest, where it came from), or (None, None) when nothing states one."""
    if configured:
        return configured.lower(), "NHUMAN_MODEL_SHA256"
    card = card_path(model)
    if card.is_file():
        digest = card_sha256(card)
        if digest is not None:
            return digest, f"model card {str(card)!r}"
    return None, None


def verify_model_file(model: Path, configured: str | None = None, *, required: bool = False) -> Verification:
    """Check ``model`` against its expected sha256; raises IntegrityError with the reason."""
    if not model.is_file():
        raise IntegrityError(f"model file {str(model)!r} does not exist")
    expected, source = expected_sha256(model, configured)
    digest = file_sha256(model)
    if expected is None:
        if required:
            raise IntegrityError(
                f"model file {str(model)!r} cannot be verified: no model card with a sha256 row next to it and no "
                "NHUMAN_MODEL_SHA256, and NHUMAN_MODEL_REQUIRE_SHA256 is set"
            )
        return Verification(digest, None)
    if digest != expected:
        raise IntegrityError(
            f"model file {str(model)!r} has sha256 {digest}, but {source} expects {expected}: "
            "the file is truncated, corrupt or not the expected artifact"
        )
    return Verification(digest, source)
