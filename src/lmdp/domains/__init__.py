"""Problem domains: the grid worlds of the essay's chapter 5 (LMDP and MDP) and Taxi (2.4.2).

The map format (:mod:`.maps`), the map generators (:mod:`.generators`), the grid world as a
decision problem (:mod:`.gridworld`) and Taxi (:mod:`.taxi`).
"""

from .gridworld import ACTIONS, GridWorld
from .maps import LEGEND, GridChange, Map, MapError
from .taxi import Taxi

__all__ = ["ACTIONS", "GridChange", "GridWorld", "LEGEND", "Map", "MapError", "Taxi"]
