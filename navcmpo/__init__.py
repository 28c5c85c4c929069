"""NavCMPO: critic-guided MeanFlow policy optimisation for mapless RGB-D navigation.

The library is importable without torch or pybullet: heavy modules are imported
by the functions that need them, so `navcmpo --help` stays fast.
"""

__version__ = "0.3.0"
