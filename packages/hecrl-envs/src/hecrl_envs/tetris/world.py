"""The Push-Tetris world and pusher control: the constants the env and its collector both use.

World 512 x 512 px (y down) with walls at the border; the pusher (radius 15) tracks the target
``position + ACTION_SCALE * action`` with a PD law over ``SUBSTEPS`` physics steps of ``DT`` seconds.
A module of its own so that the collector, which converts targets back into actions, needs nothing
from the env module (which in turn builds the collector).
"""

WORLD = 512.0
AGENT_RADIUS = 15.0
ACTION_SCALE = 100.0
KP, KV = 100.0, 20.0
SUBSTEPS, DT = 10, 0.01
WALL_CORNERS = ((5, 5), (506, 5), (506, 506), (5, 506))
WALL_RADIUS = 2.0
