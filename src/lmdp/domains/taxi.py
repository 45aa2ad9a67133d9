"""The Taxi domain of Dietterich (2000), the running example of the essay's section 2.4.2.

A 5 x 5 grid with four landmarks R, G, Y, B (Figure 2.3)::

    +---------+
    |R: | : :G|
    | : | : : |
    | : : : : |
    | | : | : |
    |Y| : |B: |
    +---------+

``|`` is a wall, ``:`` no wall. A passenger waits at one landmark and wants to go to another;
the taxi must navigate to the passenger, pick it up, navigate to the destination and put it
down. 25 taxi positions x 5 passenger locations (the four landmarks or "in the taxi") x 4
destinations = 500 states; six primitive actions.

References
----------
.. [1] T. G. Dietterich, "Hierarchical reinforcement learning with the MAXQ value function
   decomposition", Journal of Artificial Intelligence Research 13 (2000) 227-303.
"""

from __future__ import annotations

import math
import operator

import numpy as np
import scipy.sparse as sp

from .._validate import RngLike, resolve_rng
from ..mdp import MDP

__all__ = ["ACTIONS", "LANDMARKS", "LANDMARK_NAMES", "IN_TAXI", "MAP", "Taxi"]

#: The primitive actions, in order (Dietterich 2000; the order of Gym's ``Taxi-v3``).
ACTIONS = ("south", "north", "east", "west", "pickup", "putdown")
SOUTH, NORTH, EAST, WEST, PICKUP, PUTDOWN = range(6)
#: ``(row, col)`` of the landmarks R, G, Y, B (row 0 is the top row).
LANDMARKS = ((0, 0), (0, 4), (4, 0), (4, 3))
LANDMARK_NAMES = ("R", "G", "Y", "B")
#: Passenger location code for "in the taxi".
IN_TAXI = 4
#: The map: ``|`` between two cells is a wall.
MAP = (
    "+---------+",
    "|R: | : :G|",
    "| : | : : |",
    "| : : : : |",
    "| | : | : |",
    "|Y| : |B: |",
    "+---------+",
)
SIZE = 5
_MOVES = {SOUTH: (1, 0), NORTH: (-1, 0), EAST: (0, 1), WEST: (0, -1)}


def _reward(name: str, value) -> float:
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a finite number, got {value!r}")
    try:
        x = float(value)
    except TypeError:
        raise TypeError(f"{name} must be a finite number, got {value!r}") from None
    except ValueError:
        raise ValueError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return x


def _east_walls() -> np.ndarray:
    """``wall[r, c]``: a wall between cell ``(r, c)`` and ``(r, c + 1)``, read from :data:`MAP`."""
    wall = np.zeros((SIZE, SIZE), dtype=bool)
    for r in range(SIZE):
        line = MAP[r + 1]
        for c in range(SIZE - 1):
            wall[r, c] = line[2 * c + 2] == "|"
    return wall


class Taxi:
    """The 5 x 5 Taxi problem of Dietterich (2000) (essay 2.4.2, Figures 2.2 and 2.3).

    Parameters
    ----------
    step_reward : float, optional
        Reward of every move and of a legal pickup. Default -1.
    delivery_reward : float, optional
        Reward of the putdown that delivers the passenger (which ends the episode).
        Default +20.
    illegal_reward : float, optional
        Reward of an illegal pickup or putdown (the state does not change). Default -10.

    Raises
    ------
    TypeError
        For a reward that is not a number (a bool, None).
    ValueError
        For a reward that is not finite.

    Notes
    -----
    *States.* ``state = ((row * 5 + col) * 5 + passenger) * 4 + destination`` (the encoding
    of Gym's ``Taxi-v3``), with ``passenger`` in ``0..3`` (waiting at landmark R, G, Y, B)
    or :data:`IN_TAXI` = 4, and ``destination`` in ``0..3``.

    *Dynamics* (deterministic). ``south``/``north``/``east``/``west`` move one cell unless
    the border or a wall blocks the move (then the taxi stays); each costs ``step_reward``.
    ``pickup`` is legal when the passenger waits at the taxi's cell: it goes into the taxi
    (``step_reward``). ``putdown`` is legal only with the passenger in the taxi at the
    destination: the passenger is delivered and the episode ends (``delivery_reward``). An
    illegal pickup or putdown leaves the state as it is and earns ``illegal_reward``. As in
    Dietterich (2000) the passenger cannot be set down anywhere but at the destination (Gym
    lets it out at any landmark, with no effect on optimal behaviour). The rewards are the
    whole reward of the step: the default delivery earns +20 (Gym's convention), not
    -1 + 20 (pass ``delivery_reward=19, illegal_reward=-11`` for that reading of the paper).

    *End of the episode.* The 100 states with the passenger *at* its destination (out of
    the taxi) are reached only by a successful delivery: they are the terminal states of
    :meth:`to_mdp`, absorbing with reward 0. No extra "done" state is needed, so states of
    the MDP and of this class coincide. The other 400 states are live; the 300 with the
    passenger waiting at a landmark other than its destination are the start states.

    References
    ----------
    .. [1] T. G. Dietterich, "Hierarchical reinforcement learning with the MAXQ value
       function decomposition", JAIR 13 (2000) 227-303 (the Taxi problem, its Figure 1).

    Examples
    --------
    >>> taxi = Taxi()
    >>> s = taxi.encode(0, 0, 0, 1)  # taxi at R, passenger at R, going to G
    >>> taxi.decode(s)
    (0, 0, 0, 1)
    >>> taxi.step(s, 4)  # pickup
    (17, -1.0, False)
    >>> taxi.n_states, taxi.n_actions, taxi.initial_states().size
    (500, 6, 300)
    """

    n_rows = SIZE
    n_cols = SIZE
    n_states = SIZE * SIZE * 5 * 4
    n_actions = len(ACTIONS)
    actions = ACTIONS

    def __init__(self, *, step_reward: float = -1.0, delivery_reward: float = 20.0, illegal_reward: float = -10.0):
        self.step_reward = _reward("step_reward", step_reward)
        self.delivery_reward = _reward("delivery_reward", delivery_reward)
        self.illegal_reward = _reward("illegal_reward", illegal_reward)
        self._next, self._reward, self._terminal = self._build()
        for arr in (self._next, self._reward, self._terminal):
            arr.setflags(write=False)

    # ------------------------------------------------------------------ encoding
    @staticmethod
    def encode(row: int | np.ndarray, col: int | np.ndarray, passenger: int | np.ndarray,
               destination: int | np.ndarray) -> int | np.ndarray:
        """State index of ``(row, col, passenger, destination)``.

        Parameters
        ----------
        row, col : int or array_like of int
            Taxi cell, ``0..4`` (row 0 at the top).
        passenger : int or array_like of int
            ``0..3`` for a landmark R, G, Y, B, ``4`` (:data:`IN_TAXI`) in the taxi.
        destination : int or array_like of int
            ``0..3``.

        Returns
        -------
        int or ndarray of int
            An int for scalar arguments, else an array (broadcast).

        Raises
        ------
        ValueError
            For a component out of range.

        Examples
        --------
        >>> Taxi.encode(4, 4, 4, 3)
        499
        """
        parts = [np.asarray(x) for x in (row, col, passenger, destination)]
        for name, x, hi in zip(("row", "col", "passenger", "destination"), parts, (SIZE, SIZE, 5, 4)):
            if x.dtype.kind not in "iu":
                raise TypeError(f"{name} must be an integer, got {x.tolist()!r}")
            if x.size and (x.min() < 0 or x.max() >= hi):
                raise ValueError(f"{name} must be in [0, {hi}), got {x.tolist()!r}")
        r, c, p, d = (x.astype(np.int64) for x in parts)
        s = ((r * SIZE + c) * 5 + p) * 4 + d
        return int(s) if s.ndim == 0 else s

    @classmethod
    def decode(cls, state: int | np.ndarray) -> tuple:
        """``(row, col, passenger, destination)`` of a state (or of an array of states).

        Parameters
        ----------
        state : int or array_like of int
            In ``[0, 500)``.

        Returns
        -------
        tuple of four ints, or of four arrays

        Raises
        ------
        ValueError
            For a state out of range.
        TypeError
            For a state that is not an integer.

        Examples
        --------
        >>> Taxi.decode(499)
        (4, 4, 4, 3)
        """
        s = np.asarray(state)
        if s.dtype.kind not in "iu":
            raise TypeError(f"state must be an integer, got {s.tolist()!r}")
        s = s.astype(np.int64)
        if s.size and (s.min() < 0 or s.max() >= cls.n_states):
            raise ValueError(f"state must be in [0, {cls.n_states}), got {s.tolist()!r}")
        d = s % 4
        p = (s // 4) % 5
        c = (s // 20) % SIZE
        r = s // 100
        if s.ndim == 0:
            return int(r), int(c), int(p), int(d)
        return r, c, p, d

    # ------------------------------------------------------------------ dynamics
    def _build(self):
        S, A = self.n_states, self.n_actions
        s = np.arange(S)
        r, c, p, d = self.decode(s)
        terminal = p == d  # passenger delivered (out of the taxi at its destination)
        east_wall = _east_walls()
        nxt = np.empty((S, A), dtype=np.int64)
        rew = np.full((S, A), self.step_reward)
        # moves
        nr = np.minimum(r + 1, SIZE - 1)
        nxt[:, SOUTH] = self.encode(nr, c, p, d)
        nr = np.maximum(r - 1, 0)
        nxt[:, NORTH] = self.encode(nr, c, p, d)
        blocked = (c == SIZE - 1) | east_wall[r, np.minimum(c, SIZE - 2)]
        nxt[:, EAST] = self.encode(r, np.where(blocked, c, c + 1), p, d)
        blocked = (c == 0) | east_wall[r, np.maximum(c - 1, 0)]
        nxt[:, WEST] = self.encode(r, np.where(blocked, c, c - 1), p, d)
        # pickup / putdown
        at = np.full(S, -1)  # landmark index of the taxi's cell, -1 if none
        for k, (lr, lc) in enumerate(LANDMARKS):
            at[(r == lr) & (c == lc)] = k
        can_pick = (p < IN_TAXI) & (at == p) & ~terminal
        nxt[:, PICKUP] = np.where(can_pick, self.encode(r, c, np.full(S, IN_TAXI), d), s)
        rew[:, PICKUP] = np.where(can_pick, self.step_reward, self.illegal_reward)
        can_put = (p == IN_TAXI) & (at == d)
        nxt[:, PUTDOWN] = np.where(can_put, self.encode(r, c, np.where(can_put, d, 0), d), s)
        rew[:, PUTDOWN] = np.where(can_put, self.delivery_reward, self.illegal_reward)
        nxt[terminal] = s[terminal, None]
        rew[terminal] = 0.0
        return nxt, rew, terminal

    @property
    def next_states(self) -> np.ndarray:
        """``next_states[s, a]``: the successor of ``s`` under action ``a``, shape (500, 6), read-only."""
        return self._next

    @property
    def rewards(self) -> np.ndarray:
        """``rewards[s, a]``: the reward of that step, shape (500, 6), read-only (0 on terminals)."""
        return self._reward

    @property
    def terminal(self) -> np.ndarray:
        """Terminal mask, shape (500,): the passenger is at its destination (delivered)."""
        return self._terminal

    def step(self, state: int, action: int) -> tuple[int, float, bool]:
        """One transition.

        Parameters
        ----------
        state : int
        action : int
            Index into :data:`ACTIONS`.

        Returns
        -------
        next_state : int
        reward : float
        done : bool
            Whether ``next_state`` is terminal (the passenger was delivered). A terminal
            ``state`` stays where it is with reward 0.

        Raises
        ------
        ValueError
            For a state or action out of range.
        """
        s = self._state(state)
        a = operator.index(action)
        if not 0 <= a < self.n_actions:
            raise ValueError(f"action must be in [0, {self.n_actions}), got {a}")
        s2 = int(self._next[s, a])
        return s2, float(self._reward[s, a]), bool(self._terminal[s2])

    def _state(self, state) -> int:
        s = operator.index(state)
        if not 0 <= s < self.n_states:
            raise ValueError(f"state must be in [0, {self.n_states}), got {s}")
        return s

    # ------------------------------------------------------------------ the MDP
    def to_mdp(self, *, discount: float = 1.0) -> MDP:
        """The Taxi problem as an :class:`~lmdp.mdp.MDP` (deterministic, 500 states, 6 actions).

        Parameters
        ----------
        discount : float, optional
            ``0 < gamma <= 1``; default 1 (total reward until the delivery, as in
            Dietterich 2000).

        Returns
        -------
        MDP
            ``P[a][s, next_states[s, a]] = 1`` and ``R[s, a] = rewards[s, a]``; the 100
            delivered states are terminal (absorbing, reward 0), see the class notes.

        Examples
        --------
        >>> from lmdp.planning import value_iteration
        >>> taxi = Taxi()
        >>> V = value_iteration(taxi.to_mdp()).V
        >>> float(V[taxi.encode(0, 0, 0, 1)])  # pickup at R, 8 moves to G, putdown
        11.0
        """
        S = self.n_states
        rows = np.arange(S)
        ones = np.ones(S)
        P = [sp.csr_matrix((ones, (rows, self._next[:, a])), shape=(S, S)) for a in range(self.n_actions)]
        return MDP(P, np.array(self._reward), self._terminal.copy(), discount=discount)

    # ------------------------------------------------------------------ starts
    def initial_states(self) -> np.ndarray:
        """The 300 start states: the passenger waits at a landmark other than its destination.

        Returns
        -------
        ndarray of int, increasing
        """
        s = np.arange(self.n_states)
        _, _, p, d = self.decode(s)
        return s[(p < IN_TAXI) & (p != d)]

    def sample_start(self, rng: RngLike = None) -> int:
        """A start state drawn uniformly from :meth:`initial_states`.

        Parameters
        ----------
        rng : int, numpy.random.Generator or None
            A generator (advanced in place) or a seed for ``numpy.random.default_rng``.

        Returns
        -------
        int

        Raises
        ------
        TypeError
            For an ``rng`` that is neither a seed nor a Generator.
        """
        rng = resolve_rng(rng, where="Taxi.sample_start")
        starts = self.initial_states()
        return int(starts[rng.integers(starts.size)])

    # ------------------------------------------------------------------ text
    def render(self, state: int) -> str:
        """The map with the taxi and the passenger drawn (ASCII).

        The taxi is ``T`` (``@`` when carrying the passenger); the letter of the landmark
        where the passenger waits is lower case; a legend line below the map names the
        passenger's place and the destination.

        Parameters
        ----------
        state : int

        Returns
        -------
        str
            Seven map lines and a legend line, joined by newlines.

        Examples
        --------
        >>> print(Taxi().render(Taxi.encode(2, 2, 0, 1)))
        +---------+
        |r: | : :G|
        | : | : : |
        | : :T: : |
        | | : | : |
        |Y| : |B: |
        +---------+
        taxi (2, 2), passenger at R, destination G
        """
        r, c, p, d = self.decode(self._state(state))
        lines = [list(line) for line in MAP]
        if p < IN_TAXI:
            pr, pc = LANDMARKS[p]
            lines[pr + 1][2 * pc + 1] = LANDMARK_NAMES[p].lower()
        lines[r + 1][2 * c + 1] = "@" if p == IN_TAXI else "T"
        where = "in the taxi" if p == IN_TAXI else f"at {LANDMARK_NAMES[p]}"
        status = " (delivered)" if self._terminal[self.encode(r, c, p, d)] else ""
        legend = f"taxi ({r}, {c}), passenger {where}, destination {LANDMARK_NAMES[d]}{status}"
        return "\n".join("".join(line) for line in lines) + "\n" + legend

    def __repr__(self) -> str:
        return (f"Taxi(5 x 5, n_states={self.n_states}, step_reward={self.step_reward:g}, "
                f"delivery_reward={self.delivery_reward:g}, illegal_reward={self.illegal_reward:g})")
