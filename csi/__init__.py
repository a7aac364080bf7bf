"""The numpy-only core of HyNN-Locate: geometry, dataset stores, synthetic channel, features, noise.

It imports no other package of this project; everything downstream (model_export, service,
simulator_client) builds on it.
"""

__version__ = "0.1.0"
