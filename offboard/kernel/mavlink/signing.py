"""MAVLink 2 signing keys on disk: ``security.signing_key_file``, read by the app and by the bridge alike.

The file holds the 32-byte secret as 64 hexadecimal characters (surrounding whitespace ignored). Like an SSH
private key it must be a regular file that neither its group nor others may read or write (mode 0600 or
stricter), else it is refused. The all-zero key is refused too: MAVLink reserves it for "signing off".
``slungload keygen FILE`` writes a fresh one (:func:`write_key`); it never overwrites a file.

A relative path is taken from the working directory, the same for the app and for the bridge it starts.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink.codec import KEY_BYTES
from offboard.kernel.mission import Mission

KEY_NAME = "security.signing_key_file"
MAX_FILE_BYTES = 4096


class SigningKeyError(BadInput):
    """A signing key file that cannot be used: names the file, the key and why (exit 2)."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {KEY_NAME}: {reason}")


def read_key(path: str | Path) -> bytes:
    """The 32-byte secret of a key file; SigningKeyError if it is missing, too open, or not 64 hex characters."""
    try:
        info = os.stat(path)
    except OSError as exc:
        raise SigningKeyError(path, f"cannot read the key: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise SigningKeyError(path, "not a regular file")
    if info.st_mode & 0o077:
        raise SigningKeyError(path, f"group or others may access it (mode {stat.S_IMODE(info.st_mode):04o}); "
                                    f"chmod 600 {path}")
    if info.st_size > MAX_FILE_BYTES:
        raise SigningKeyError(path, f"too large for a key ({info.st_size} bytes)")
    try:
        text = Path(path).read_bytes().decode("ascii").strip()
    except OSError as exc:
        raise SigningKeyError(path, f"cannot read the key: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        text = ""
    if len(text) != 2 * KEY_BYTES or any(c not in "0123456789abcdefABCDEF" for c in text):
        raise SigningKeyError(path, f"must hold {2 * KEY_BYTES} hexadecimal characters (a {KEY_BYTES}-byte "
                                    "secret); write one with: slungload keygen FILE")
    key = bytes.fromhex(text)
    if key == bytes(KEY_BYTES):
        raise SigningKeyError(path, "the all-zero key means no signing in MAVLink; write one with slungload keygen")
    return key


def key_of(m: Mission) -> bytes | None:
    """The mission's signing key (None: ``security.signing_key_file`` is empty, the link is not signed)."""
    path = m.security.signing_key_file
    return read_key(path) if path else None


def write_key(path: str | Path) -> None:
    """Write a new random key to path, mode 0600; SigningKeyError if the file exists (never overwritten)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(path, "the file exists; refusing to overwrite a key") from None
    except OSError as exc:
        raise SigningKeyError(path, f"cannot write the key: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, (secrets.token_hex(KEY_BYTES) + "\n").encode("ascii"))
    finally:
        os.close(fd)
