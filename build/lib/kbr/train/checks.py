"""Input checks shared by the train modules (in the style of kornia's ``KORNIA_CHECK_SHAPE``).

``check_shape(x, "B 3 H W", "images")`` raises unless ``x`` is a tensor of 4 dimensions whose second is 3.
A pattern is one entry per dimension: an entry made of digits must equal that size, any other name (``B``,
``H``) matches any size, and names are not compared with each other. A ``*`` first matches any number of
leading dimensions, a ``*`` last any number of trailing ones. Sizes known only at run time go in with an
f-string: ``check_shape(K, f"{B} 3 3", "K")``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def _entries(shape: str | Sequence[str | int]) -> list[str]:
    return shape.split() if isinstance(shape, str) else [str(s) for s in shape]


def check_shape(x: torch.Tensor, shape: str | Sequence[str | int], name: str) -> None:
    """Raise unless ``x`` is a tensor matching the dimension pattern ``shape``.

    Args:
        x: the tensor to check.
        shape: the pattern, e.g. ``"B 3 H W"``, ``"* 3 3"`` or ``["B", 4, 4]`` (see the module docstring).
        name: what ``x`` is called in the error message.

    Raises:
        TypeError: ``x`` is not a ``torch.Tensor``.
        ValueError: ``x`` has another number of dimensions, or a fixed size differs.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    want = _entries(shape)
    dims = tuple(x.shape)
    if want[:1] == ["*"]:
        fixed, ok = want[1:], x.ndim >= len(want) - 1
        got = dims[len(dims) - len(fixed):] if ok else dims
    elif want[-1:] == ["*"]:
        fixed, ok = want[:-1], x.ndim >= len(want) - 1
        got = dims[:len(fixed)]
    else:
        fixed, ok = want, x.ndim == len(want)
        got = dims
    if not ok or any(w.isdigit() and int(w) != d for w, d in zip(fixed, got)):
        raise ValueError(f"{name} must be ({', '.join(want)}), got {dims}")
