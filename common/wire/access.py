"""Who may join the graph: a credentials file for zenoh's user/password authentication.

The file holds one ``user:password`` per line (zenoh's ``usrpwd`` dictionary format). The launcher's router
admits only the users listed; every process it starts, and ``moped worker``/``record``/``replay`` given the
same file, connects as the file's first user (or the one named). A session without a listed user and its
password is refused at connection time, so it can neither publish frames nor receive results. The password
travels in the zenoh handshake, not in plain sight on a command line; keep the file readable by its owner
only (``chmod 600``), and use TLS links too when the graph spans untrusted networks.
"""
from __future__ import annotations

import os
import stat
import sys
from pathlib import Path


class AccessError(ValueError):
    """An unusable credentials file; one line naming the file and the fault."""


def read_credentials(path: str | Path) -> list[tuple[str, str]]:
    """The (user, password) pairs of a credentials file, in file order."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise AccessError(f"credentials {path}: cannot read ({type(exc).__name__})") from None
    pairs = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise AccessError(f"credentials {path}: line {n}: expected user:password")
        if user != user.strip() or password != password.strip():  # zenoh would compare the spaces too
            raise AccessError(f"credentials {path}: line {n}: the user or password has leading or trailing "
                              f"whitespace")
        pairs.append((user, password))
    if not pairs:
        raise AccessError(f"credentials {path}: no user:password line")
    if os.name == "posix" and path.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        print(f"moped: warning: credentials {path} can be read by other users (chmod 600 it)", file=sys.stderr)
    return pairs


def login(path: str | Path, user: str | None = None) -> tuple[str, str]:
    """The (user, password) to connect with: the named user's line, else the file's first."""
    pairs = read_credentials(path)
    if user is None:
        return pairs[0]
    for pair in pairs:
        if pair[0] == user:
            return pair
    raise AccessError(f"credentials {path}: no line for user '{user}'")
