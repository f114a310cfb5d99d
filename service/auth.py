"""Bearer tokens, roles and the studies each token may touch; shared by both transports (docs/security.md).

The token file (``mboa serve --token-file PATH`` or ``MBOA_TOKEN_FILE``) is JSON::

    {"tokens": [
        {"name": "ops", "role": "admin", "sha256": "<64 hex digits>"},
        {"name": "lab-robots", "role": "worker", "sha256": "...", "studies": ["arm-*", "cartpole"]},
        {"name": "dashboard", "role": "read", "token": "<the token itself>"}
    ]}

Each entry names its holder (unique), its role and either the SHA-256 hex digest of its token (what
``mboa token new`` prints) or the token itself (hashed on load; the file is then as secret as the token).
``studies`` (fnmatch patterns of study names, default every study) limits which studies a ``read`` or
``worker`` token may touch; an ``admin`` token touches every study, so it takes no ``studies``.

Roles and actions: ``read`` may ``read`` (the GET routes and queries); ``worker`` may also ``create`` a
study and ``run`` it (ask, add, tell, heartbeat, fail); ``admin`` may do everything, the ``admin`` action
included, which deleting a study needs.

The presented token is hashed and its digest compared with :func:`hmac.compare_digest` against every stored
digest, without stopping at a match: the time taken does not depend on which token matched, on how many
leading bytes of a digest agree, or on whether any did. Nothing here echoes a presented token.

Without a token file (:meth:`Authenticator.open`) authentication is off and every caller is an admin;
``mboa serve`` then refuses to bind anything but a loopback address unless ``--insecure-no-auth``.
This module imports neither FastAPI nor Zenoh.
"""

from __future__ import annotations

import fnmatch
import hashlib
import hmac
import json
import logging
import os
import re
import secrets
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("mboa.service.auth")

ROLES = ("read", "worker", "admin")
ACTIONS = ("read", "create", "run", "admin")
ROLE_ACTIONS = {
    "read": frozenset({"read"}),
    "worker": frozenset({"read", "create", "run"}),
    "admin": frozenset(ACTIONS),
}
ENTRY_KEYS = frozenset({"name", "role", "sha256", "token", "studies"})
_HEX_DIGEST = re.compile(r"[0-9a-fA-F]{64}")
MAX_NAME_LENGTH = 128


class Unauthorized(Exception):
    """No token, a malformed ``Authorization`` value or an unknown token: 401, code ``unauthorized``."""

    status = 401
    code = "unauthorized"


class Forbidden(Exception):
    """A known token whose role or studies do not allow the request (or a wrong trial secret): 403."""

    status = 403
    code = "forbidden"


def token_digest(token: str) -> str:
    """The SHA-256 hex digest of a token, as the token file keeps it."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_token() -> str:
    """A new random token: 32 bytes (256 bits) from :mod:`secrets`, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


@dataclass(frozen=True)
class Principal:
    """Who sent a request: the token file entry's name and role, and the studies it may touch."""

    name: str
    role: str
    studies: tuple[str, ...] = ("*",)  # fnmatch patterns of study names (case-sensitive)

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"role {self.role!r} is not one of {', '.join(ROLES)}")
        if isinstance(self.studies, str) or not self.studies:
            raise ValueError("studies must be a non-empty tuple of study name patterns")

    def allows(self, action: str, study: str | None = None) -> bool:
        """Whether this principal may do ``action`` (on ``study``, when the action concerns one).

        ``study`` None asks about the action in general (listing studies is ``read`` with no study; the
        list is then filtered with ``allows("read", name)``).
        """
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r} (one of {', '.join(ACTIONS)})")
        if action not in ROLE_ACTIONS[self.role]:
            return False
        if self.role == "admin" or study is None:
            return True
        return any(fnmatch.fnmatchcase(study, pattern) for pattern in self.studies)


# The caller when authentication is off: everyone may do everything.
ANONYMOUS_ADMIN = Principal("anonymous", "admin")


def _check_token_text(token: object, where: str) -> str:
    if not isinstance(token, str) or not token:
        raise ValueError(f"{where}: 'token' must be a non-empty string")
    if not token.isascii() or not token.isprintable() or " " in token:
        raise ValueError(f"{where}: 'token' must be printable ASCII without spaces (it travels in a header)")
    return token


def _parse_entry(entry: object, where: str) -> tuple[bytes, Principal]:
    if not isinstance(entry, dict):
        raise ValueError(f"{where}: must be an object with name, role and sha256 (or token)")
    unknown = sorted(set(entry) - ENTRY_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}")
    name = entry.get("name")
    if (
        not isinstance(name, str)
        or not name
        or name != name.strip()
        or not name.isprintable()
        or len(name) > MAX_NAME_LENGTH
    ):
        raise ValueError(f"{where}: 'name' must be a printable string of 1 to {MAX_NAME_LENGTH} characters")
    where = f"{where} ({name!r})"
    role = entry.get("role")
    if role not in ROLES:
        raise ValueError(f"{where}: role {role!r} is not one of {', '.join(ROLES)}")
    if ("sha256" in entry) == ("token" in entry):
        raise ValueError(f"{where}: give exactly one of 'sha256' (the token's digest) or 'token'")
    if "sha256" in entry:
        digest = entry["sha256"]
        if not isinstance(digest, str) or not _HEX_DIGEST.fullmatch(digest):
            raise ValueError(f"{where}: 'sha256' must be 64 hexadecimal digits (the token's SHA-256)")
        digest = digest.lower()
    else:
        digest = token_digest(_check_token_text(entry["token"], where))
    studies = entry.get("studies", ["*"])
    if "studies" in entry and role == "admin":
        raise ValueError(
            f"{where}: an admin token covers every study; remove 'studies' or use role worker/read"
        )
    if (
        not isinstance(studies, list)
        or not studies
        or not all(isinstance(pattern, str) and pattern and pattern.isprintable() for pattern in studies)
    ):
        raise ValueError(f"{where}: 'studies' must be a non-empty list of study name patterns")
    return bytes.fromhex(digest), Principal(name, role, tuple(studies))


def parse_tokens(document: object, source: str = "token file") -> list[tuple[bytes, Principal]]:
    """The (digest, principal) pairs of a token file's JSON document; ValueError with a one-line message."""
    if not isinstance(document, dict) or set(document) != {"tokens"}:
        raise ValueError(f'{source}: must be a JSON object with one key, "tokens": {{"tokens": [...]}}')
    tokens = document["tokens"]
    if not isinstance(tokens, list):
        raise ValueError(f"{source}: 'tokens' must be a list")
    if not tokens:
        raise ValueError(f"{source}: no tokens (without tokens, leave out --token-file)")
    entries = [_parse_entry(entry, f"{source}: token {i + 1}") for i, entry in enumerate(tokens)]
    names: set[str] = set()
    digests: dict[bytes, str] = {}
    for digest, principal in entries:
        if principal.name in names:
            raise ValueError(f"{source}: the name {principal.name!r} is given twice")
        names.add(principal.name)
        if digest in digests:
            raise ValueError(f"{source}: {digests[digest]!r} and {principal.name!r} have the same token")
        digests[digest] = principal.name
    return entries


def _read_document(path: Path) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ValueError(f"cannot read the token file {str(path)!r}: {error.strerror or error}") from None
    except UnicodeDecodeError:
        raise ValueError(f"token file {str(path)!r}: not UTF-8 text") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(
            f"token file {str(path)!r}: not JSON ({error.msg} at line {error.lineno}, column {error.colno})"
        ) from None


class Authenticator:
    """Turns a request's credentials into a :class:`Principal` and checks what it may do.

    ``enabled`` is False when no tokens are configured (:meth:`open`): every request is then made by
    :data:`ANONYMOUS_ADMIN`, whatever its credentials.
    """

    def __init__(self, entries: list[tuple[bytes, Principal]] | None = None):
        self._entries = list(entries or ())
        self.enabled = bool(self._entries)

    @classmethod
    def open(cls) -> Authenticator:
        """No tokens configured: authentication off."""
        return cls()

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> Authenticator:
        """The tokens of a token file. ValueError (one line, naming the file, never a token) if it is bad."""
        path = Path(path)
        document = _read_document(path)
        entries = parse_tokens(document, f"token file {str(path)!r}")
        if any("token" in entry for entry in document["tokens"]):
            try:
                mode = path.stat().st_mode
            except OSError:
                mode = 0
            if mode & (stat.S_IRWXG | stat.S_IRWXO):
                log.warning(
                    "token file %s holds plain tokens and is readable by others (mode %o): chmod 600 it, "
                    "or keep sha256 digests instead",
                    path,
                    stat.S_IMODE(mode),
                )
        return cls(entries)

    @property
    def principals(self) -> list[Principal]:
        return [principal for _, principal in self._entries]

    def authenticate(self, credentials: str | None) -> Principal:
        """The principal of ``credentials`` (``"Bearer <token>"``, the HTTP ``Authorization`` value and the
        Zenoh attachment alike). Raises :class:`Unauthorized` when tokens are configured and it is missing,
        malformed or unknown."""
        if not self.enabled:
            return ANONYMOUS_ADMIN
        if not credentials:
            raise Unauthorized("a bearer token is required (Authorization: Bearer <token>)")
        scheme, _, token = credentials.strip().partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise Unauthorized("credentials must be 'Bearer <token>'")
        presented = hashlib.sha256(token.encode("utf-8", "replace")).digest()
        match = None
        for digest, principal in self._entries:  # every digest compared: no early exit on a match
            if hmac.compare_digest(digest, presented):
                match = principal
        if match is None:
            raise Unauthorized("unknown token")
        return match

    def authorize(self, principal: Principal, action: str, study: str | None = None) -> None:
        """Raise :class:`Forbidden` unless ``principal`` may do ``action`` (on ``study``)."""
        if principal.allows(action, study):
            return
        if action not in ROLE_ACTIONS[principal.role]:
            raise Forbidden(f"{principal.name!r} (role {principal.role}) may not {action}")
        raise Forbidden(f"{principal.name!r} may not {action} study {study!r}")

    def check(self, credentials: str | None, action: str, study: str | None = None) -> Principal:
        """:meth:`authenticate`, then :meth:`authorize`; returns the principal."""
        principal = self.authenticate(credentials)
        self.authorize(principal, action, study)
        return principal


def token_entry(name: str, role: str, token: str, studies: list[str] | None = None) -> dict:
    """The token file entry of ``token`` (its digest, never the token), validated like a file's entry."""
    entry: dict = {"name": name, "role": role, "sha256": token_digest(token)}
    if studies:
        entry["studies"] = list(studies)
    _parse_entry(entry, "the new token")
    return entry


def add_to_file(path: str | os.PathLike, entry: dict) -> None:
    """Append ``entry`` to the token file at ``path`` (created with mode 0600 if it does not exist).

    The whole file is checked with the entry added (a duplicate name or token is a ValueError and the file
    is left as it was), then replaced atomically; an existing file keeps its permissions.
    """
    path = Path(path)
    if path.exists():
        document = _read_document(path)
        parse_tokens(document, f"token file {str(path)!r}")  # the file as it is must be valid
        mode = stat.S_IMODE(path.stat().st_mode)
    else:
        document, mode = {"tokens": []}, 0o600
    document["tokens"].append(entry)
    parse_tokens(document, f"token file {str(path)!r}")
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(descriptor, mode)
        with os.fdopen(descriptor, "w", encoding="utf-8") as file:
            json.dump(document, file, indent=2)
            file.write("\n")
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
