"""A tiny explicit registry: a plain dict with register / get / names.

Unknown or duplicate names raise with the list of known ones. Used for model architectures
(refiners, bases), named configurations and execution paths; nothing is discovered by import magic.
"""

from __future__ import annotations

from typing import Callable, Generic, Iterable, TypeVar

T = TypeVar("T")


class UnknownNameError(KeyError):
    """Raised for a name that is not registered; the message lists the known names."""

    def __init__(self, kind: str, name: str, known: Iterable[str]):
        self.kind, self.name, self.known = kind, name, sorted(known)
        super().__init__(f"unknown {kind} {name!r}; known: {', '.join(self.known) or '(none)'}")

    def __str__(self) -> str:  # KeyError would otherwise quote the whole message
        return self.args[0]


class Registry(Generic[T]):
    def __init__(self, kind: str):
        self.kind = kind
        self._items: dict[str, T] = {}

    def register(self, name: str, item: T | None = None):
        """``registry.register(name, item)`` or, as a decorator, ``@registry.register(name)``."""
        if item is None:

            def decorator(obj: T) -> T:
                self.register(name, obj)
                return obj

            return decorator
        if name in self._items:
            raise ValueError(f"duplicate {self.kind} {name!r}; already registered: {', '.join(sorted(self._items))}")
        self._items[name] = item
        return item

    def get(self, name: str) -> T:
        try:
            return self._items[name]
        except KeyError:
            raise UnknownNameError(self.kind, name, self._items) from None

    def names(self) -> list[str]:
        return sorted(self._items)

    def in_order(self) -> list[str]:
        """The names in registration order."""
        return list(self._items)

    def unregister(self, name: str) -> T:
        """Remove ``name`` (what registered it at run time takes it back); returns its item."""
        item = self.get(name)
        del self._items[name]
        return item

    def __contains__(self, name: object) -> bool:
        return name in self._items


# Architectures buildable from a model card: name -> builder(config: dict) -> torch.nn.Module.
# Bases register under their own names ("lmscnet", "lmscnet-ss", "scpnet", "js3c", "sgsc"),
# the refiner under "s2d2". Checkpoint loading (models.checkpoints) goes through this.
ARCHITECTURES: Registry[Callable[[dict], object]] = Registry("architecture")
