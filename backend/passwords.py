"""Password hashing (scrypt from the standard library) and the password policy.

A stored hash names its own parameters, `scrypt$<n>$<r>$<p>$<salt hex>$<key hex>`, so that the
cost can be raised later without breaking the hashes already stored: verification reads the
parameters from the string, and `needs_rehash` tells when a hash was made with other ones.
"""

from __future__ import annotations

import hashlib
import hmac
import os

SCHEME = "scrypt"
# scrypt's cost (n: CPU and memory, 128 * n * r bytes = 16 MiB here), block size and
# parallelism: the usual interactive-login setting, about 60 ms a hash on one core here
SCRYPT_N = 2**14
SCRYPT_R = 8
SCRYPT_P = 1
SALT_BYTES = 16
KEY_BYTES = 32
# the largest parameters a stored hash may name: a damaged row cannot make one verification
# allocate gigabytes
MAX_SCRYPT_MEMORY = 256 * 1024 * 1024

MIN_PASSWORD_CHARS = 8
MAX_PASSWORD_CHARS = 1024

# Verified instead when a name has no password to check (no such user, or one without a
# password), so that those answers take as long as a wrong password. It hashes 32 random bytes
# that were thrown away: no password verifies against it.
DUMMY_HASH = (
    "scrypt$16384$8$1$940b90888289bef4360c803f5c16553a$"
    "de75f1c9be746539327d9b64644f704c561ea8e572b06ef9d0c7f452f27b2569"
)


def password_problem(password: str) -> str | None:
    """What is wrong with a new password under the policy (8 .. 1024 characters), or None.
    Long passphrases are welcome; the upper bound only keeps request bodies small."""
    if len(password) < MIN_PASSWORD_CHARS:
        return f"at least {MIN_PASSWORD_CHARS} characters"
    if len(password) > MAX_PASSWORD_CHARS:
        return f"at most {MAX_PASSWORD_CHARS} characters"
    return None


def _encode(password: str) -> bytes:
    # surrogatepass: a JSON string may carry a lone surrogate (\ud800); it still hashes
    # (deterministically) instead of raising
    return password.encode("utf-8", "surrogatepass")


def _scrypt(password: str, salt: bytes, *, n: int, r: int, p: int, dklen: int) -> bytes:
    # OpenSSL needs 128 * r * (n + p + 2) bytes; allow a little more than that
    maxmem = 128 * r * (n + p + 2) + 1024 * 1024
    return hashlib.scrypt(_encode(password), salt=salt, n=n, r=r, p=p, dklen=dklen, maxmem=maxmem)


def hash_password(password: str) -> str:
    """The stored form of a password: scrypt with the current parameters and a fresh random
    salt, as `scrypt$n$r$p$<salt hex>$<key hex>`."""
    salt = os.urandom(SALT_BYTES)
    key = _scrypt(password, salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=KEY_BYTES)
    return f"{SCHEME}${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${key.hex()}"


def _parse(stored: str) -> tuple[int, int, int, bytes, bytes] | None:
    """(n, r, p, salt, key) of a stored hash, or None when it is not one this module made."""
    parts = stored.split("$")
    if len(parts) != 6 or parts[0] != SCHEME:
        return None
    try:
        n, r, p = (int(x) for x in parts[1:4])
        salt, key = bytes.fromhex(parts[4]), bytes.fromhex(parts[5])
    except ValueError:
        return None
    sane = n > 1 and n & (n - 1) == 0 and r >= 1 and p >= 1 and salt and 16 <= len(key) <= 64
    if not sane or 128 * r * (n + p + 2) > MAX_SCRYPT_MEMORY:
        return None
    return n, r, p, salt, key


def verify_password(password: str, stored: str) -> bool:
    """Whether `password` matches a stored hash (with the parameters the hash names); the keys
    are compared in constant time. A malformed stored hash matches nothing."""
    parsed = _parse(stored)
    if parsed is None:
        return False
    n, r, p, salt, key = parsed
    candidate = _scrypt(password, salt, n=n, r=r, p=p, dklen=len(key))
    return hmac.compare_digest(candidate, key)


def needs_rehash(stored: str) -> bool:
    """Whether a stored hash was made with other parameters than the current ones (it is then
    replaced at the user's next sign-in)."""
    parsed = _parse(stored)
    if parsed is None:
        return True
    n, r, p, salt, key = parsed
    return (n, r, p, len(salt), len(key)) != (SCRYPT_N, SCRYPT_R, SCRYPT_P, SALT_BYTES, KEY_BYTES)
