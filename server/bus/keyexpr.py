"""Zenoh key-expression matching in pure Python (for :class:`~server.bus.memory.InMemoryBus`).

A key expression is a ``/``-separated list of non-empty *chunks*. Wildcards:

* ``*``  — exactly one chunk (any non-empty chunk);
* ``**`` — zero or more chunks;
* ``$*`` inside a chunk — any, possibly empty, run of characters within that chunk
  (``r$*`` matches ``r``, ``r1`` and ``robot``).

``matches(key_expr, key)`` says whether a concrete key (no wildcards) belongs to the set
``key_expr`` denotes; ``intersects(a, b)`` whether two key expressions share at least one
concrete key. Both follow the semantics of zenoh's ``KeyExpr.intersects``. :func:`validate`
rejects what zenoh rejects (empty chunks, ``#``/``?``, a stray ``*`` or ``$``, ``**/**``,
``**/*``) with a message saying why.
"""

from __future__ import annotations

from functools import lru_cache

__all__ = ["intersects", "is_concrete", "matches", "split_selector", "validate"]

_STAR = "\x00"  # stands for ``$*`` inside a chunk pattern


def validate(key_expr: str) -> str:
    """Return ``key_expr`` if it is a canonical zenoh key expression, else raise ValueError."""
    _chunks(key_expr)
    return key_expr


def is_concrete(key: str) -> bool:
    """True if ``key`` is a valid key expression without any wildcard."""
    return "*" not in validate(key)


def split_selector(selector: str) -> tuple[str, str]:
    """``(key_expr, parameters)`` of a selector ``key/expr?a=1;b=2`` (parameters may be '')."""
    key_expr, _, params = selector.partition("?")
    return validate(key_expr), params


def matches(key_expr: str, key: str) -> bool:
    """True if the concrete ``key`` is one of the keys denoted by ``key_expr``.

    Raises ValueError if either is not a valid key expression or ``key`` has wildcards.
    """
    if "*" in key:
        validate(key)
        raise ValueError(f"key {key!r} must be concrete (no wildcards)")
    return _intersects(_chunks(key_expr), _chunks(key))


def intersects(a: str, b: str) -> bool:
    """True if some concrete key is denoted by both key expressions ``a`` and ``b``."""
    return _intersects(_chunks(a), _chunks(b))


@lru_cache(maxsize=4096)
def _chunks(key_expr: str) -> tuple[str, ...]:
    if not key_expr:
        raise ValueError("key expression is empty")
    if "#" in key_expr or "?" in key_expr:
        raise ValueError(f"key expression {key_expr!r}: '#' and '?' are forbidden")
    chunks = key_expr.split("/")
    out: list[str] = []
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise ValueError(
                f"key expression {key_expr!r}: empty chunk (leading, trailing or double '/')"
            )
        if chunk in ("*", "**"):
            if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                nxt = chunks[i + 1]
                fix = "**" if nxt == "**" else "*/**"
                raise ValueError(
                    f"key expression {key_expr!r}: '**/{nxt}' is not canonical (write {fix!r})"
                )
            out.append(chunk)
            continue
        pattern = chunk.replace("$*", _STAR)
        if pattern == _STAR:
            raise ValueError(f"key expression {key_expr!r}: a chunk '$*' must be written '*'")
        if "*" in pattern:
            raise ValueError(
                f"key expression {key_expr!r}: '*' must be a whole chunk, '**' or '$*'"
            )
        if "$" in pattern:
            raise ValueError(f"key expression {key_expr!r}: '$' is only allowed in '$*'")
        if _STAR + _STAR in pattern:
            raise ValueError(f"key expression {key_expr!r}: '$*$*' is not canonical")
        out.append(pattern)
    return tuple(out)


def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    # Fast path: no wildcards at all.
    if a == b:
        return True
    return _chunk_lists_intersect(a, b)


@lru_cache(maxsize=16384)
def _chunk_lists_intersect(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        key = (i, j)
        hit = memo.get(key)
        if hit is not None:
            return hit
        if i == len(a) and j == len(b):
            result = True
        elif i < len(a) and a[i] == "**":
            # ``**`` matches nothing, or swallows b's next chunk (whatever it stands for).
            result = go(i + 1, j) or (j < len(b) and go(i, j + 1))
        elif j < len(b) and b[j] == "**":
            result = go(i, j + 1) or (i < len(a) and go(i + 1, j))
        elif i == len(a) or j == len(b):
            result = False
        else:
            result = _chunks_intersect(a[i], b[j]) and go(i + 1, j + 1)
        memo[key] = result
        return result

    return go(0, 0)


def _chunks_intersect(p: str, q: str) -> bool:
    """Whether two single chunks (neither ``**``) share a concrete chunk."""
    if p == "*" or q == "*" or p == q:
        return True
    if _STAR not in p and _STAR not in q:
        return False
    return _globs_intersect(p, q)


@lru_cache(maxsize=4096)
def _globs_intersect(p: str, q: str) -> bool:
    """Whether two patterns whose only wildcard is ``_STAR`` (any substring) share a string.

    Canonical chunks always hold a literal character besides ``$*``, so any common string
    is non-empty, as a chunk must be.
    """
    memo: dict[tuple[int, int], bool] = {}

    def go(i: int, j: int) -> bool:
        key = (i, j)
        hit = memo.get(key)
        if hit is not None:
            return hit
        if i == len(p) and j == len(q):
            result = True
        elif i < len(p) and p[i] == _STAR:
            result = go(i + 1, j) or (j < len(q) and go(i, j + 1))
        elif j < len(q) and q[j] == _STAR:
            result = go(i, j + 1) or (i < len(p) and go(i + 1, j))
        elif i == len(p) or j == len(q):
            result = False
        else:
            result = p[i] == q[j] and go(i + 1, j + 1)
        memo[key] = result
        return result

    return go(0, 0)
