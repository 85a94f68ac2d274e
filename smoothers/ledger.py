"""The factors of the iSAM2 graph, by index, each with the landmark it belongs to (or none)."""

from __future__ import annotations

import gtsam


class FactorLedger:
    """Factor ``i`` is the ``i``-th added since the last `compact`, with its landmark id or ``None``.

    A removed factor keeps its index (and its slot, empty) until `compact`, which renumbers the live
    factors ``0 .. len - 1`` in order: what a rebuild from the live factors does to the graph.
    """

    def __init__(self):
        self._factors: list[gtsam.NonlinearFactor | None] = []  # None: removed
        self._landmark: list[int | None] = []
        self._by_landmark: dict[int, list[int]] = {}
        self._removed = 0  # empty slots (kept: the bench asks the live count every frame)

    def __len__(self) -> int:
        """The number of live factors."""
        return len(self._factors) - self._removed

    @property
    def next_index(self) -> int:
        """The index of the next factor added."""
        return len(self._factors)

    def add(self, factor: gtsam.NonlinearFactor, landmark_id: int | None = None) -> None:
        if landmark_id is not None:
            self._by_landmark.setdefault(landmark_id, []).append(len(self._factors))
        self._factors.append(factor)
        self._landmark.append(landmark_id)

    def factor(self, i: int) -> gtsam.NonlinearFactor:
        return self._factors[i]

    def landmark(self, i: int) -> int | None:
        return self._landmark[i]

    def live(self) -> list[int]:
        """Indices of the live factors, in order."""
        return [i for i, f in enumerate(self._factors) if f is not None]

    def factors(self) -> list[gtsam.NonlinearFactor]:
        """The live factors, in order."""
        return [f for f in self._factors if f is not None]

    def since(self, start: int) -> list[int]:
        """Indices of the live factors added at index ``start`` or later."""
        return [i for i in range(start, len(self._factors)) if self._factors[i] is not None]

    def landmarks(self) -> list[int]:
        """The landmarks given factors since the last `compact` (and not removed with `remove_landmark`)."""
        return list(self._by_landmark)

    def of_landmark(self, landmark_id: int) -> list[int]:
        """Indices of the live factors of ``landmark_id``."""
        return [i for i in self._by_landmark.get(landmark_id, []) if self._factors[i] is not None]

    def remove(self, i: int) -> bool:
        """Remove factor ``i``; False if it was already removed."""
        live = self._factors[i] is not None
        self._factors[i] = None
        self._removed += live
        return live

    def remove_landmark(self, landmark_id: int) -> int:
        """Remove every factor of ``landmark_id``; the number that were live."""
        return sum(self.remove(i) for i in self._by_landmark.pop(landmark_id, []))

    def compacted_index(self, i: int) -> int:
        """The index that index ``i`` becomes at `compact`: the live factors before it."""
        return i - self._factors[:i].count(None)

    def compact(self) -> None:
        """Drop the removed factors and renumber the live ones in order."""
        live = [(f, lid) for f, lid in zip(self._factors, self._landmark) if f is not None]
        self._factors, self._landmark, self._by_landmark, self._removed = [], [], {}, 0
        for f, lid in live:
            self.add(f, lid)
