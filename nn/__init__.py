"""Neural-network prediction models (excitation data, training, the network as a model).

This package is filled by the identification work; for now it only reserves the name.
"""

__all__: list[str] = []
