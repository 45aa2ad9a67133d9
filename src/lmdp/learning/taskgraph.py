"""The Taxi task graph of MAXQ (Dietterich 2000, Figure 2; essay Figure 2.2), as integer tables.

::

    Root -> Get, Put
    Get  -> Navigate(t) for t in R, G, Y, B; Pickup
    Put  -> Navigate(t) for t in R, G, Y, B; Putdown
    Navigate(t) -> south, north, east, west

:class:`Hierarchy` holds a task graph over a finite deterministic domain (children,
termination predicates, state abstractions) in the arrays the compiled loops of
:mod:`lmdp.learning.maxq` read; :func:`taxi_hierarchy` builds Taxi's.

References
----------
.. [1] T. G. Dietterich, "Hierarchical reinforcement learning with the MAXQ value function
   decomposition", Journal of Artificial Intelligence Research 13 (2000) 227-303.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..domains.taxi import IN_TAXI, LANDMARK_NAMES, LANDMARKS, Taxi

__all__ = ["Hierarchy", "TAXI_NODES", "taxi_hierarchy"]

#: Node names of the Taxi hierarchy, children before parents (primitives 0-5 are the actions).
TAXI_NODES = (
    "south", "north", "east", "west", "pickup", "putdown",
    *(f"navigate({t})" for t in LANDMARK_NAMES),
    "get", "put", "root",
)
_N_PRIM = 6
_NAV = 6
_GET, _PUT, _ROOT = 10, 11, 12
_MAX_CHILDREN = 5


# ============================================================================ the hierarchy
@dataclass(frozen=True, eq=False)
class Hierarchy:
    """A MAXQ task graph over a finite deterministic domain, as integer tables.

    Attributes
    ----------
    names : tuple of str
        Node names; nodes are numbered so that children come before parents, the
        primitives first (node ``a < n_primitive`` is action ``a``), the root last.
    children : ndarray of int, shape (n_nodes, max_children)
        Child nodes of each composite node, padded with -1.
    n_children : ndarray of int, shape (n_nodes,)
    terminated : ndarray of bool, shape (n_nodes, S)
        Termination predicates ``T_i(s)`` of the composite nodes (False for primitives). A
        composite child is executable in ``s`` only where it is not terminated.
    abstraction : ndarray of int, shape (n_nodes, max_children, S)
        ``abstraction[i, k, s]``: the table row that stands for ``s`` in ``C(i, ., k)``
        (``abstraction[a, 0, s]`` for ``V(a, .)`` of a primitive); states with the same row
        share the entry (Dietterich's state abstractions). The identity when off.
    abstract : bool
        Whether the state abstractions are on.
    n_primitive : int
        Number of primitive actions (nodes ``0 .. n_primitive - 1``); Taxi's six by default.
    """

    names: tuple
    children: np.ndarray = field(repr=False)
    n_children: np.ndarray = field(repr=False)
    terminated: np.ndarray = field(repr=False)
    abstraction: np.ndarray = field(repr=False)
    abstract: bool
    n_primitive: int = _N_PRIM

    @property
    def n_nodes(self) -> int:
        """Number of nodes, primitives included."""
        return len(self.names)

    @property
    def root(self) -> int:
        """The root node (the last)."""
        return len(self.names) - 1

    @property
    def is_primitive(self) -> np.ndarray:
        """``(n_nodes,)`` bool: which nodes are primitive actions."""
        return np.arange(self.n_nodes) < self.n_primitive

    def index(self, node: int | str) -> int:
        """The number of a node given by name or number.

        Parameters
        ----------
        node : int or str
            A name of :attr:`names` or a number in ``[0, n_nodes)``.

        Returns
        -------
        int

        Raises
        ------
        ValueError
            For an unknown name or a number out of range.
        """
        if isinstance(node, str):
            try:
                return self.names.index(node)
            except ValueError:
                raise ValueError(f"unknown node {node!r}; nodes: {', '.join(self.names)}") from None
        i = int(node)
        if not 0 <= i < self.n_nodes:
            raise ValueError(f"node must be in [0, {self.n_nodes}), got {node!r}")
        return i


def taxi_hierarchy(taxi: Taxi, *, abstraction: bool = True) -> Hierarchy:
    """The Taxi task graph of Dietterich (2000), Figure 2 (essay Figure 2.2).

    Parameters
    ----------
    taxi : Taxi
        The domain (its landmarks and state encoding).
    abstraction : bool, optional
        Use Dietterich's state abstractions (default True); False gives every subtask the
        full 500 states.

    Returns
    -------
    Hierarchy
        Nodes :data:`TAXI_NODES`. Termination predicates: ``navigate(t)`` when the taxi is
        at landmark ``t``; ``get`` when the passenger is in the taxi; ``put`` when it is not;
        every composite node also at the end of the episode (``root`` only then). All
        pseudo-rewards are zero: each ``navigate(t)`` ends only at its target, so the
        recursively optimal policy is optimal (Dietterich 2000).

    Notes
    -----
    The abstractions (Dietterich 2000, state abstraction), by which part of the state each entry
    depends on: ``V(move)`` on nothing (always ``step_reward``); ``V(pickup)`` on the taxi
    cell and the passenger's place; ``V(putdown)`` on the taxi cell and the destination
    (``put`` runs only with the passenger in the taxi); ``C(navigate(t), s, move)`` on the
    taxi cell; ``C(get, s, navigate(t))`` on the passenger's place (after ``navigate(t)``
    the taxi is at ``t``, and ``get`` ignores the destination); ``C(get, s, pickup)`` on the
    taxi cell and the passenger; ``C(put, s, navigate(t))`` on the destination;
    ``C(put, s, putdown)`` on the taxi cell and the destination; ``C(root, s, get)`` on the
    passenger and the destination; ``C(root, s, put) = 0`` (``put`` ends ``root``).
    """
    if not isinstance(taxi, Taxi):
        raise TypeError(f"expected a Taxi, got {type(taxi).__name__}")
    S = taxi.n_states
    n = len(TAXI_NODES)
    children = np.full((n, _MAX_CHILDREN), -1, dtype=np.int64)
    n_children = np.zeros(n, dtype=np.int64)
    navs = [_NAV + t for t in range(4)]
    kids = {**{_NAV + t: [0, 1, 2, 3] for t in range(4)}, _GET: navs + [4], _PUT: navs + [5], _ROOT: [_GET, _PUT]}
    for i, ks in kids.items():
        children[i, :len(ks)] = ks
        n_children[i] = len(ks)
    s = np.arange(S)
    r, c, p, d = taxi.decode(s)
    done = taxi.terminal
    term = np.zeros((n, S), dtype=bool)
    for t, (lr, lc) in enumerate(LANDMARKS):
        term[_NAV + t] = ((r == lr) & (c == lc)) | done
    term[_GET] = (p == IN_TAXI) | done
    term[_PUT] = p != IN_TAXI  # includes the delivered states
    term[_ROOT] = done
    amap = np.broadcast_to(s, (n, _MAX_CHILDREN, S)).copy()
    if abstraction:
        zero = np.zeros(S, dtype=np.int64)
        enc = taxi.encode
        amap[0:4, 0] = 0
        amap[4, 0] = enc(r, c, p, zero)
        amap[5, 0] = enc(r, c, np.full(S, IN_TAXI), d)
        for t in range(4):
            amap[_NAV + t, 0:4] = enc(r, c, zero, zero)
        for k in range(4):
            amap[_GET, k] = enc(zero, zero, p, zero)
            amap[_PUT, k] = enc(zero, zero, np.full(S, IN_TAXI), d)
        amap[_GET, 4] = enc(r, c, p, zero)
        amap[_PUT, 4] = enc(r, c, np.full(S, IN_TAXI), d)
        amap[_ROOT, 0] = enc(zero, zero, p, d)
        amap[_ROOT, 1] = 0
    for arr in (children, n_children, term, amap):
        arr.setflags(write=False)
    return Hierarchy(TAXI_NODES, children, n_children, term, amap, bool(abstraction))
