"""Offboard flight control of a multirotor's slung load under unknown wind.

The control law is the dynamic backstepping controller of "Aerial slung-load position tracking under
unknown wind forces"; equation numbers in docstrings refer to that paper.
"""

__version__ = "0.1.0"
