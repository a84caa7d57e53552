"""The key that signs model updates on the bus (HMAC-SHA256, ``schema.model_signature``).

Like a MAVLink signing key it is a shared secret in a file: 64 hex digits, or a one-word
passphrase (key = its sha256, the MAVProxy rule of ``mavlink_link.passphrase_to_key``).
Every process that publishes or takes models over the bus (the daemon with ``--learner
external`` or ``--adopt-from``, ``dfav-fc learner``) reads the same file: ``--model-key
FILE``, by default ``$XDG_CONFIG_HOME/dfav/model.key`` (``~/.config/dfav/model.key``),
which the first process to need it creates with a random key (mode 0600). Processes on one
machine therefore agree without any setup; across machines, copy the file (see
docs/deployment.md).
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from dfav_fc.adapters.mavlink_link import load_signing_key

log = logging.getLogger("dfav_fc.model_key")


class ModelKeyError(ValueError):
    """The model key file is unreadable or malformed."""


def default_key_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "dfav" / "model.key"


def load_model_key(path: str | Path | None = None, *, create: bool = True) -> bytes:
    """The 32-byte key from ``path`` (default :func:`default_key_path`); a missing file is
    created with a fresh random key when ``create``. Races with another process creating
    it are safe: the file is written under a temporary name and linked into place."""
    p = Path(path) if path else default_key_path()
    if not p.exists() and create:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.{secrets.token_hex(4)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            with os.fdopen(fd, "w", encoding="ascii") as f:
                f.write(secrets.token_hex(32) + "\n")
            try:
                os.link(tmp, p)            # fails if another process made it first
                log.warning("model key: created %s (copy it to every host of the fleet)", p)
            except FileExistsError:
                pass
        finally:
            tmp.unlink(missing_ok=True)
    try:
        return load_signing_key(p)
    except (OSError, ValueError) as exc:
        raise ModelKeyError(f"model key {p}: {exc}") from exc
