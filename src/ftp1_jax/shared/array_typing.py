"""Shape and dtype annotations of arrays (jaxtyping, as openpi's ``array_typing``), checked where switched on.

The public model functions say what they take and return as ``Float[Array, "b h a"]``-style hints and carry
``@typecheck``. With checking on (``checking()``, or ``FTP1_TYPECHECK=1`` in the environment), each call runs
through jaxtyping's ``jaxtyped`` with beartype: every annotated argument and the result are checked for array type,
dtype kind and rank, and a dimension name binds one size for the whole call (``b`` of the input is ``b`` of the
output). A mismatch raises ``jaxtyping.TypeCheckError`` naming the function, the parameter, the value's dtype and
shape and the sizes bound so far. Under ``jax.jit`` the check runs once per trace, on the tracers' shapes.

Checking is off by default, so serving and training pay one flag test per call and need no beartype (a dev
dependency); the tests switch it on around the calls they check (``tests/models/test_shapes.py``).

Dimension names used across the models: ``b`` batch, ``t`` / ``s`` query / key tokens, ``d`` width, ``n`` / ``k``
query / key-value heads, ``hd`` head dim, ``h`` action horizon, ``a`` action dim, ``l`` layers.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable
from collections.abc import Iterator
from typing import Any
from typing import TypeVar

import jax
import jaxtyping
import numpy as np
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from jaxtyping import Key
from jaxtyping import Num
from jaxtyping import PRNGKeyArray
from jaxtyping import Shaped
from jaxtyping import UInt8
from jaxtyping import UInt32

__all__ = [
    "AnyArray",
    "Array",
    "Bool",
    "Float",
    "Int",
    "Key",
    "Num",
    "PRNGKeyArray",
    "Shaped",
    "UInt8",
    "UInt32",
    "checking",
    "enabled",
    "typecheck",
]

ENV_VAR = "FTP1_TYPECHECK"
AnyArray = jax.Array | np.ndarray  # where a host (numpy) array is accepted as well as a device array

_T = TypeVar("_T", bound=Callable[..., Any])
_enabled = os.environ.get(ENV_VAR, "") not in ("", "0")


def enabled() -> bool:
    """Whether ``typecheck``-ed functions check their arguments now."""
    return _enabled


@contextlib.contextmanager
def checking(on: bool = True) -> Iterator[None]:
    """Switch checking on (or off) inside the ``with`` block, restoring the previous state after it."""
    global _enabled
    before, _enabled = _enabled, on
    try:
        yield
    finally:
        _enabled = before


def typecheck(fn: _T) -> _T:
    """Decorator: ``fn`` checked by ``jaxtyping.jaxtyped(typechecker=beartype.beartype)`` while checking is on,
    else called as it is (the checked wrapper is built on the first checked call)."""
    checked: Callable[..., Any] | None = None

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        nonlocal checked
        if not _enabled:
            return fn(*args, **kwargs)
        if checked is None:
            import beartype

            checked = jaxtyping.jaxtyped(fn, typechecker=beartype.beartype)
        return checked(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
