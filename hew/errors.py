"""The base class of hew's user-facing errors.

Every error that reports bad input or a missing resource to the user (a mesh that fails
validation, an unknown template, a fit target that cannot be aligned, an output folder in the
way, ...) derives from :class:`HewError`, so a caller can catch all of them in one clause. Each
one also keeps its standard base (``ValueError`` or ``RuntimeError``), so ``except ValueError``
callers keep working.
"""

from __future__ import annotations

__all__ = ["HewError"]


class HewError(Exception):
    """A failure hew explains to the user: the message names the input, what is wrong with it and
    what to do."""
