"""The bearer token that guards the acting endpoints (the car moves; it sits on shared Wi-Fi).

The token is set in the config, or generated at first start and stored (mode 0600) in the token
file, then printed with the dashboard URL, as Jupyter does.
"""

from __future__ import annotations

import hmac
import logging
import os
import secrets
from pathlib import Path

log = logging.getLogger(__name__)


def load_or_create_token(token: str | None, token_file: str | Path) -> str:
    """The configured token, else the stored one, else a new one written to ``token_file``."""
    if token:
        return token
    path = Path(token_file).expanduser()
    try:
        stored = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        stored = ""
    if len(stored) >= 16:
        return stored
    new = secrets.token_urlsafe(24)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(new + "\n")
        log.info("generated a new API token in %s", path)
    except OSError as exc:
        log.warning("could not store the API token in %s (%s); it lasts this run only", path, exc)
    return new


def token_matches(expected: str, authorization: str | None, query_token: str | None) -> bool:
    """True when the ``Authorization: Bearer`` header or the ``token`` query holds ``expected``."""
    candidates = []
    if authorization:
        scheme, _, value = authorization.partition(" ")
        if scheme.lower() == "bearer":
            candidates.append(value.strip())
    if query_token:
        candidates.append(query_token)
    return any(hmac.compare_digest(c.encode(), expected.encode()) for c in candidates)
