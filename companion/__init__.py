"""convoy-relay companion: the flight program that runs on the UAV's companion board.

It imports nothing else of this project; the board needs only numpy, scipy, casadi,
pymavlink and eclipse-zenoh.
"""

__version__ = "0.1.0"
