"""Unpickling with an allow-list: numpy arrays and plain Python containers only.

A pickle can name any importable callable and run it while it loads, so a recorded log is never handed to
``pickle.load``. :func:`load_pickle` resolves only the globals of :data:`ALLOWED_GLOBALS` (what numpy needs to rebuild
an array or a scalar, and the containers ScenarioNet's converters write); any other name raises
:class:`RefusedPickleError`, naming the file and the class, before anything of it is called.
"""

from __future__ import annotations

import io
import pickle
from typing import FrozenSet, Tuple

#: (module, name) pairs a recorded log may refer to. numpy moved ``numpy.core`` to ``numpy._core`` in 2.0: pickles
#: written by either are accepted by either.
ALLOWED_GLOBALS: FrozenSet[Tuple[str, str]] = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("collections", "defaultdict"),
        ("collections", "OrderedDict"),
        ("builtins", "list"),
        ("builtins", "dict"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "str"),
        ("builtins", "int"),
        ("builtins", "float"),
        ("builtins", "bool"),
        ("builtins", "complex"),
        ("builtins", "bytes"),
        ("builtins", "bytearray"),
    }
)
_NUMPY_ALIASES = {"numpy._core.multiarray": "numpy.core.multiarray", "numpy.core.multiarray": "numpy._core.multiarray"}


class RefusedPickleError(ValueError):
    """A pickle names a class or function outside :data:`ALLOWED_GLOBALS`; nothing of it was run."""


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str):  # noqa: D401 - pickle's hook
        if (module, name) not in ALLOWED_GLOBALS:
            raise RefusedPickleError(
                f"{self._source}: refused to load {module}.{name} (a recorded log may hold only numpy arrays and plain "
                "containers; nothing of this file was run)"
            )
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):  # the other numpy layout
            return super().find_class(_NUMPY_ALIASES.get(module, module), name)

    def persistent_load(self, pid):  # pickle protocol hook: persistent ids are refused too
        raise RefusedPickleError(f"{self._source}: refused a persistent id {pid!r}")


def load_pickle(path: str) -> object:
    """The object pickled in ``path``, rebuilt from allowed globals only.

    :raises RefusedPickleError: the pickle names anything else.
    :raises ValueError: the file is empty, truncated or not a pickle (the message names the file).
    """
    with open(path, "rb") as f:
        data = f.read()
    return loads(data, path)


def loads(data: bytes, source: str = "<bytes>") -> object:
    """:func:`load_pickle` of bytes in memory (``source`` names them in errors)."""
    if not data:
        raise ValueError(f"{source}: the file is empty")
    try:
        return _AllowListUnpickler(io.BytesIO(data), source).load()
    except RefusedPickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, KeyError, MemoryError) as error:
        raise ValueError(f"{source}: not a readable pickle ({type(error).__name__}: {error})") from error
