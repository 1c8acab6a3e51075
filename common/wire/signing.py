"""Signed plans (issue 14): the base station signs every plan it issues with a per-run Ed25519
key; a robot given the public key drops a plan whose signature is missing or wrong.

What is signed is :func:`plan_bytes`: every field of the :class:`~common.wire.messages.Plan` but the
signature itself, in a fixed layout of its own (not the wire codec's, so a codec change cannot
change what a signature means)::

    b"rt-plan/1\\0"  ver  activate_at  robot  epoch         four int64, little-endian
    len(strategy) strategy                                   uint32, UTF-8
    n  adjacency                                             uint32, n * n bytes 0/1
    weights                                                  n * n float64
    has_positions [positions]                                one byte, n * 3 float64

The key pair is made per run by the launcher (:func:`make_keypair`, next to the run's zenoh
credentials): the private key in a file of mode 0600 that only the base station is told about
(``--plan-key PATH``), the public key in hex on every robot's command line (``--plan-pubkey``).
A restarted base station gets the same command line, so it signs with the same key.

The nodes never see a key: they take a ``signer`` (Plan -> signed Plan) and a ``verifier``
(Plan -> bool), built here from the command line by the shells, or None for unsigned plans.
``cryptography`` is imported only when one of them is built.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from pathlib import Path

import numpy as np

from common.wire.messages import Plan

SIGNATURE_SIZE = 64  # bytes of an Ed25519 signature
PUBLIC_KEY_HEX = 64  # hex digits of an Ed25519 public key (32 bytes)
_DOMAIN = b"rt-plan/1\0"
_HEAD = struct.Struct("<4q")


def plan_bytes(plan: Plan) -> bytes:
    """The canonical bytes of every field of ``plan`` except its signature (see the module doc)."""
    adj = np.ascontiguousarray(np.asarray(plan.adjacency, dtype=bool), dtype=np.uint8)
    n = adj.shape[0] if adj.ndim == 2 else -1
    if adj.shape != (n, n):
        raise ValueError(f"plan {plan.ver}: adjacency of shape {adj.shape} is not square")
    weights = np.ascontiguousarray(plan.weights, dtype="<f8")
    if weights.shape != (n, n):
        raise ValueError(f"plan {plan.ver}: weights of shape {weights.shape} do not match the adjacency")
    strategy = plan.strategy.encode("utf-8")
    parts = [_DOMAIN, _HEAD.pack(plan.ver, plan.activate_at, plan.robot, plan.epoch),
             struct.pack("<I", len(strategy)), strategy, struct.pack("<I", n), adj.tobytes(), weights.tobytes()]
    if plan.positions is None:
        parts.append(b"\0")
    else:
        pos = np.ascontiguousarray(plan.positions, dtype="<f8")
        if pos.shape != (n, 3):
            raise ValueError(f"plan {plan.ver}: positions of shape {pos.shape}, expected ({n}, 3)")
        parts += [b"\1", pos.tobytes()]
    return b"".join(parts)


class PlanSigner:
    """Plan -> the same plan with its Ed25519 signature."""

    def __init__(self, private_key):
        self._key = private_key  # a cryptography Ed25519PrivateKey

    def __call__(self, plan: Plan) -> Plan:
        return dataclasses.replace(plan, signature=self._key.sign(plan_bytes(plan)))

    def verifier(self) -> PlanVerifier:
        return PlanVerifier(self._key.public_key())


class PlanVerifier:
    """Plan -> whether its signature is this key's signature of its fields."""

    def __init__(self, public_key):
        self._key = public_key  # a cryptography Ed25519PublicKey

    def __call__(self, plan: Plan) -> bool:
        from cryptography.exceptions import InvalidSignature

        sig = plan.signature
        if type(sig) is not bytes or len(sig) != SIGNATURE_SIZE:
            return False
        try:
            data = plan_bytes(plan)
        except (ValueError, TypeError, AttributeError):
            return False
        try:
            self._key.verify(sig, data)
        except InvalidSignature:
            return False
        return True

    @property
    def public_hex(self) -> str:
        from cryptography.hazmat.primitives import serialization

        raw = self._key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
        return raw.hex()


# --- keys ----------------------------------------------------------------------------------------
def new_signer() -> PlanSigner:
    """A signer with a fresh key that lives in memory only (the in-memory engine, tests)."""
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return PlanSigner(ed25519.Ed25519PrivateKey.generate())


def make_keypair(folder: Path) -> tuple[Path, str]:
    """A fresh key pair for a run: the private key written to ``folder/plan-signing.key`` (PEM,
    mode 0600, folder created 0700), the public key returned in hex."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    key = ed25519.Ed25519PrivateKey.generate()
    path = folder / "plan-signing.key"
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(pem)
    return path, PlanSigner(key).verifier().public_hex


def load_signer(path: str | Path) -> PlanSigner:
    """The signer of a private key file written by :func:`make_keypair`; ValueError naming the
    file and the reason when it cannot be used."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"--plan-key {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--plan-key {path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ValueError(f"--plan-key {path}: not an Ed25519 key")
    return PlanSigner(key)


def verifier_from_hex(text: str) -> PlanVerifier:
    """The verifier of a public key in hex (``--plan-pubkey``); ValueError saying why not."""
    from cryptography.hazmat.primitives.asymmetric import ed25519

    if len(text) != PUBLIC_KEY_HEX:
        raise ValueError(f"--plan-pubkey: expected {PUBLIC_KEY_HEX} hex digits (an Ed25519 public key), "
                         f"got {len(text)} characters")
    try:
        raw = bytes.fromhex(text)
    except ValueError:
        raise ValueError("--plan-pubkey: not hexadecimal") from None
    return PlanVerifier(ed25519.Ed25519PublicKey.from_public_bytes(raw))
