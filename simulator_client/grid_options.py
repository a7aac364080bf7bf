"""The experiment grid's option names, importable without numpy (``hynn --help`` builds its
parser from them); what a blockage does is :mod:`simulator_client.blockage`'s."""

from wire import FILTER_MODES

#: ``off`` (the raw estimate) and the service's filter modes.
KALMAN_CHOICES: tuple[str, ...] = ("off", *FILTER_MODES)
#: Filter modes the grid runs only when asked for: Monte Carlo localisation, the adaptive EKF.
ASKED_ONLY = ("mcl", "adaptive")
#: The filter options of the experiment grid by default.
GRID_KALMAN = tuple(k for k in KALMAN_CHOICES if k not in ASKED_ONLY)

#: ``none``: today's runs; ``person``: one crossing between robot and array; ``cabinet``: one
#: standing for good (in the worlds that have one).
BLOCKAGES = ("none", "person", "cabinet")
