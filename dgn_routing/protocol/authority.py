"""Who may change a running network: Ed25519 keys, signatures and their checks. No rclpy.

The Fast DDS build in the ROS wheels carries no security plugins (no SROS2), so the
authority is checked in the application, with ``cryptography``'s Ed25519:

- **Keys.** :func:`keygen` writes an operator and a trainer key pair (PEM; the private
  files mode 0600). A network's parameters name the public keys it trusts for each right
  (:data:`RIGHTS`): ``trust_weights`` (the trainer's broadcasts), ``trust_swaps`` (the
  operator's live swaps) and ``trust_faults`` (the operator's link faults).
- **What is signed.** :func:`weights_payload` binds a weights broadcast's network, name,
  version, the SHA-256 of its safetensors bytes and of its sidecar; :func:`request_payload`
  binds a fault request's network, kind, link, router, nonce and issue time. A signature
  is only ever checked over bytes computed from the message itself, so a field changed in
  transit fails the check.
- **Replays.** A weights broadcast must be newer than the last *signed* one a node took (an
  unsigned one is rejected before its version is looked at, so no stranger can lock the
  network out with version 2**32 - 1); a request must be issued within :data:`WINDOW_S`
  of now and carry a nonce not seen in that window (:class:`ReplayGuard`).
"""

from __future__ import annotations

import hashlib
import os
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RIGHTS", "WINDOW_S", "AuthorityError", "Signer", "Trust", "ReplayGuard", "keygen", "key_id",
           "load_private_key", "load_public_key", "weights_payload", "request_payload"]

RIGHTS = ("weights", "swaps", "faults")
WINDOW_S = 30.0  # a request older or newer than this is refused: clocks of hosts agree this well (NTP)


class AuthorityError(ValueError):
    """A key file that is missing, unreadable or of the wrong kind (one line, exit 2)."""


def key_id(public_bytes: bytes) -> str:
    """A public key's short name: the first 16 hex digits of the SHA-256 of its raw bytes."""
    return hashlib.sha256(public_bytes).hexdigest()[:16]


def _raw(public_key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def _load_key(path: str | Path, private: bool):
    """An Ed25519 key from a PEM file, or AuthorityError naming the file and the problem."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

    path = Path(path)
    what, kind = ("key file", "private key") if private else ("trusted key", "public key")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise AuthorityError(f"{what} {path}: {exc.strerror or exc}") from None
    try:
        key = serialization.load_pem_private_key(data, password=None) if private else \
            serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise AuthorityError(f"{what} {path}: not a PEM {kind}{' without a password' if private else ''} "
                             f"({exc})") from None
    if not isinstance(key, Ed25519PrivateKey if private else Ed25519PublicKey):
        raise AuthorityError(f"{what} {path}: a {type(key).__name__.lstrip('_')}, not an Ed25519 {kind}")
    return key


def load_private_key(path: str | Path):
    return _load_key(path, private=True)


def load_public_key(path: str | Path):
    return _load_key(path, private=False)


def keygen(folder: str | Path, names: tuple[str, ...] = ("operator", "trainer")) -> dict[str, tuple[Path, Path]]:
    """``NAME.key`` (private, mode 0600) and ``NAME.pub`` for each name; never overwrites."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name in names:
        private, public = folder / f"{name}.key", folder / f"{name}.pub"
        for p in (private, public):
            if p.exists():
                raise AuthorityError(f"{p} exists: keys are never overwritten")
    for name in names:
        private, public = folder / f"{name}.key", folder / f"{name}.pub"
        key = Ed25519PrivateKey.generate()
        fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # owner-only from the first byte
        with os.fdopen(fd, "wb") as f:
            f.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption()))
        public.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                         serialization.PublicFormat.SubjectPublicKeyInfo))
        out[name] = (private, public)
    return out


def _field(b: bytes) -> bytes:
    return struct.pack("<I", len(b)) + b  # length-prefixed: no two field lists encode alike


def weights_payload(network: str, name: str, version: int, safetensors: bytes, sidecar_json: str) -> bytes:
    return b"".join([b"dgn-weights-v1", _field(network.encode()), _field(name.encode()), struct.pack("<Q", version),
                     hashlib.sha256(safetensors).digest(), hashlib.sha256(sidecar_json.encode()).digest()])


def request_payload(network: str, kind: str, link: int, router: int, nonce: bytes, issued_ns: int) -> bytes:
    return b"".join([b"dgn-request-v1", _field(network.encode()), _field(kind.encode()),
                     struct.pack("<qqQ", link, router, issued_ns), _field(bytes(nonce))])


@dataclass
class Signer:
    """A private key that signs: its ``key_id`` goes with every signature."""

    key: object

    @classmethod
    def from_file(cls, path: str | Path) -> Signer:
        return cls(load_private_key(path))

    @property
    def key_id(self) -> str:
        return key_id(_raw(self.key.public_key()))

    def sign(self, payload: bytes) -> bytes:
        return self.key.sign(payload)


@dataclass
class Trust:
    """The public keys a network trusts, by right."""

    keys: dict[str, dict[str, object]] = field(default_factory=lambda: {r: {} for r in RIGHTS})

    @classmethod
    def from_files(cls, **files_by_right) -> Trust:
        """``Trust.from_files(weights=[...], swaps=[...], faults=[...])``; every file must load."""
        trust = cls()
        for right, files in files_by_right.items():
            if right not in RIGHTS:
                raise AuthorityError(f"no right {right!r}: one of {', '.join(RIGHTS)}")
            for path in files:
                key = load_public_key(path)
                trust.keys[right][key_id(_raw(key))] = key
        return trust

    def check(self, rights: tuple[str, ...], signer: str, signature: bytes, payload: bytes) -> str:
        """'' if ``signer`` holds one of ``rights`` and signed ``payload``; else why not."""
        if not signer and not signature:
            return "not signed"
        key = next((self.keys[r][signer] for r in rights if signer in self.keys[r]), None)
        if key is None:
            return f"signed by key {signer or '?'}, which this network does not trust for {' or '.join(rights)}"
        from cryptography.exceptions import InvalidSignature

        try:
            key.verify(bytes(signature), payload)
        except InvalidSignature:
            return f"the signature of key {signer} does not match the message"
        return ""


class ReplayGuard:
    """Requests inside the time window, each nonce once."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_ns = int(window_s * 1e9)
        self.seen: dict[bytes, int] = {}  # nonce -> issue time, kept while inside the window

    def check(self, nonce: bytes, issued_ns: int, now_ns: int | None = None) -> str:
        now_ns = time.time_ns() if now_ns is None else now_ns
        if abs(now_ns - issued_ns) > self.window_ns:
            return (f"issued {(now_ns - issued_ns) / 1e9:+.1f} s from now, "
                    f"outside the {self.window_ns / 1e9:.0f} s window")
        if len(nonce) < 16:
            return "its nonce is shorter than 16 bytes"
        nonce = bytes(nonce)
        if nonce in self.seen:
            return "a replay (its nonce was used before)"
        self.seen = {n: t for n, t in self.seen.items() if abs(now_ns - t) <= self.window_ns}
        self.seen[nonce] = issued_ns
        return ""
