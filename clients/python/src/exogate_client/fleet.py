"""Which gate server a device uses when it is given several: a sticky, stable hash of its device
id over the list (rendezvous, or highest-random-weight, hashing), and the order it fails over in.

The same definition as the Rust client's (``exogate_client::rendezvous_order``); a committed
fixture (``clients/exogate-client/tests/data/rendezvous.json``) that both test suites check holds
the two equal:

1. Each endpoint is reduced to its **key**: surrounding spaces removed, a leading ``scheme://``
   removed, trailing ``/`` removed, ASCII-lowercased. So ``box-0:50051`` (this client's target
   form) and the Rust client's ``http://box-0:50051`` are the same box.
2. The **weight** of a box for a device is ``mix(fnv1a64(device_id + b"\\0" + key))``: 64-bit
   FNV-1a over the UTF-8 bytes, then the splitmix64 finaliser.
3. The device's **order** is the boxes by weight, highest first (equal weights: the smaller key
   first). The first is its home box.

The order depends only on the set of keys, not on how the list is ordered or written, and is the
same on every machine and run (Python's ``hash()`` is randomised per process and is not used).
Removing a box moves only the devices whose home it was; adding one takes about ``1/n`` of them.
"""

from __future__ import annotations

from typing import List, Optional, Sequence

_MASK = (1 << 64) - 1


def endpoint_key(endpoint: str) -> str:
    """The key a box is hashed under."""
    e = endpoint.strip()
    if "://" in e:
        e = e.split("://", 1)[1]
    return _ascii_lower(e.rstrip("/"))


def _ascii_lower(s: str) -> str:
    # Only A-Z change, as Rust's to_ascii_lowercase.
    return "".join(chr(ord(c) + 32) if "A" <= c <= "Z" else c for c in s)


def _fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & _MASK
    return h


def _mix(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def rendezvous_weight(device_id: str, key: str) -> int:
    """The weight of the box with key ``key`` for ``device_id`` (higher ranks first)."""
    return _mix(_fnv1a64(device_id.encode("utf-8") + b"\0" + key.encode("utf-8")))


def rendezvous_order(device_id: str, endpoints: Sequence[str]) -> List[int]:
    """The device's order over ``endpoints``: indices, its home box first, then the boxes it
    fails over to in turn. Endpoints with the same key are one box (the first listed)."""
    seen = set()
    ranked = []
    for i, e in enumerate(endpoints):
        key = endpoint_key(e)
        if key in seen:
            continue
        seen.add(key)
        ranked.append((rendezvous_weight(device_id, key), key.encode("utf-8"), i))
    ranked.sort(key=lambda t: (-t[0], t[1]))
    return [i for _, _, i in ranked]


def home_index(device_id: str, endpoints: Sequence[str]) -> Optional[int]:
    """The device's home box (an index into ``endpoints``); None for an empty list."""
    order = rendezvous_order(device_id, endpoints)
    return order[0] if order else None


def after_loss(order: Sequence[int], lost: int) -> List[int]:
    """The attempt order after the stream on box ``lost`` was lost: ``order`` with it last."""
    v = [i for i in order if i != lost]
    if lost in order:
        v.append(lost)
    return v
